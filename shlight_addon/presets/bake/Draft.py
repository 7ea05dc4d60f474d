import bpy
settings = bpy.context.scene.shlight

settings.order = 3
settings.bake_rays = 64
