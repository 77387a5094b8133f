"""The simulator: airframe and flight physics, collisions, depth and RGB views, the stop detector and the assistant's
hints. Pure JAX (except the renderer and the MuJoCo C depth backend); imports only `ttsjax.world`."""
