"""Spherical-harmonics math, numpy only (never imports bpy). See ``basis`` for the conventions."""
