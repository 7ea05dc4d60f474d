"""Lighting to SH, the CPU reference of the unified shading, and shader sources; never imports bpy."""
