"""vpnav: Visual Prompt Navigation, follow a route drawn on a top-view map."""

__version__ = "0.1.0"
