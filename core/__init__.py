"""Blender-free numerical core of TetraQuads (numpy, scipy, trimesh only).

Nothing here imports ``bpy`` or ``gpu``: it can be reused and tested without Blender.
"""
