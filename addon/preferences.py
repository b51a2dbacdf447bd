"""The add-on's preferences: where torch comes from."""
import bpy
from bpy.props import StringProperty

from . import deps


class OdakPreferences(bpy.types.AddonPreferences):
    bl_idname = deps.ADDON

    torch_path: StringProperty(
        name="torch site-packages", subtype="DIR_PATH", default="",
        description="A site-packages folder with torch 2.x built for Blender's Python version, e.g. "
                    "~/odak-torch/lib/python3.11/site-packages (empty: Blender's own Python path)")

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "torch_path")
        ok, text = deps.torch_status(context)
        layout.label(text=text, icon="CHECKMARK" if ok else "ERROR")
        layout.operator("odak.check_torch", icon="FILE_REFRESH")
        steps = layout.column(align=True)
        steps.label(text=f"Blender's Python is {deps.python_version()}. To make a torch for it:")
        steps.label(text=f"  python{deps.python_version()} -m venv ~/odak-torch")
        steps.label(text="  ~/odak-torch/bin/pip install torch==2.13.0   (Windows: odak-torch\\Scripts\\pip)")
        steps.label(text=f"then set the path above to ~/odak-torch/lib/python{deps.python_version()}/site-packages"
                         " (Windows: odak-torch\\Lib\\site-packages)")


classes = (OdakPreferences,)
