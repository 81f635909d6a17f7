"""Navigation: view memory, retrieval navigator, OMPL SE(2) planner and base follower."""
