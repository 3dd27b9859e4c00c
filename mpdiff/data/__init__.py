"""Demonstrations on disk, dataset descriptions, normalisation and training windows."""
