import bpy
volume = bpy.context.object.shlight

volume.volume_use_spacing = False
volume.volume_resolution = (16, 16, 8)
volume.volume_rays = 512
