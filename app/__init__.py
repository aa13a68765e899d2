"""Stride: a short-horizon personalization service."""
