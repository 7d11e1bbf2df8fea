"""study-server: run the AvE Lunar Lander user study (and its simulations) reproducibly."""

__version__ = "0.1.0"
