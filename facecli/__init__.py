"""facecli: a statistical 3-D appearance model of the human face from textured scans."""

__version__ = "0.1.0"
