"""Lie-group geometry: SO(3) in :mod:`so3`, SE(3), twists and products of exponentials in :mod:`se3`."""
