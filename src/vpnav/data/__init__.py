"""Datasets on disk: episodes, floor maps and node2pix, view features, visual prompts."""
