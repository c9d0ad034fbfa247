"""procam training (never imports blender_scenes)."""
