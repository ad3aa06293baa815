"""Synthetic data: virtual RGB-D scanning of meshes (:mod:`.scanner`)."""
