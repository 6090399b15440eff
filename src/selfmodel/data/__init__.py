"""Datasets: the on-disk format, simulated collection, ingest of real recordings."""

from .format import Dataset, Pose, make_split
from .ply import read_ply, write_ply

__all__ = ["Dataset", "Pose", "make_split", "read_ply", "write_ply"]
