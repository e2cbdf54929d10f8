"""An example plug-in of approxik: the problem ``approxik-reach:reach`` (see :mod:`approxik_reach.reach`)."""
