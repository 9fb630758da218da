"""Embree ray casting: egocentric views at any pose, 36-view panoramas, top-view floor maps."""
