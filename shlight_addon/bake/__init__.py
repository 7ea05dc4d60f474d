"""Ray casting and visibility bakes (PRT vertices, probe volumes), numpy + embreex, never imports bpy."""
