"""The world: maps, target objects, episodes and splits, instruction text. Host-side NumPy data; imports no other
ttsjax layer."""
