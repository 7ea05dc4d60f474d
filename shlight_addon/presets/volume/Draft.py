import bpy
volume = bpy.context.object.shlight

volume.volume_use_spacing = False
volume.volume_resolution = (6, 6, 4)
volume.volume_rays = 64
