"""The Blender side of odak-blender: core objects become Blender datablocks and back.

Importing this package does not import bpy; the modules that need Blender import it
themselves, so `python -m odak_blender bench` runs without Blender.
"""
