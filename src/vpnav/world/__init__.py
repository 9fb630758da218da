"""Scenes and navigation graphs: procedural houses, real scan meshes, MP3D connectivity, map frames."""
