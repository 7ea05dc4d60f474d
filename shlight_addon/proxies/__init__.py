"""Sphere-set proxies for moving casters (fitting and error measures), numpy only, never imports bpy."""
