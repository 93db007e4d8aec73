"""The depth camera model and ray casting against a triangle mesh: the rendering that the simulator,
the scene tools and the oracle share."""
