"""The tap-to-navigate web page."""
