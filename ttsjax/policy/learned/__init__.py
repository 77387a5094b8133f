"""Learned navigators: demonstrations from the train split (`demos`), the CMA policy (`cma`: cross-modal
attention, a mixture of Gaussians over the body-frame waypoint), its training (`train`) and `CMAProposer`
(`proposer`: a JAX-native proposer that Explore-Refine-Select can test-time scale). See docs/learned.md.

Body frame (labels, network inputs and outputs): x forward (along the UAV's yaw), y LEFT, z up;
world = position + Rz(yaw) @ body.
"""
