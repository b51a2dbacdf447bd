"""Odak for Blender: mark objects as light sources, optical elements and a detector, trace
them with odak-blender's torch core, draw the rays, show the detector's image, render.

The sidebar of the 3D view (N), tab "Odak". torch comes from the path in the add-on's
preferences (see README.md); nothing here imports it until an operator runs.
"""
import bpy

from . import deps, operators, panels, preferences, properties

classes = (*preferences.classes, *operators.classes, *panels.classes)


def register():
    properties.register()
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
    properties.unregister()
    deps.remove_paths()
