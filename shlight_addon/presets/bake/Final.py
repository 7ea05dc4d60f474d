import bpy
settings = bpy.context.scene.shlight

settings.order = 4
settings.bake_rays = 512
