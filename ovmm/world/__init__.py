"""The world: procedural kitchens, fixtures, tasks, PandaOmron via robosuite, the ego camera."""
