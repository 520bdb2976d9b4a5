"""What runs on a drone or its ground station. Never imports torch or pybullet."""

__version__ = "0.1.0"
