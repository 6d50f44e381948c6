"""Geometry between images: the camera model, local features, and the geometric
verification of retrieval candidates (see each module)."""
