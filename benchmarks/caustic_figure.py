"""The README's caustic figure: the target, the caustic (the command's independent re-trace)
and the Blender render of the designed system, side by side.

    python -m odak_blender caustic horse --out caustic
    python -m odak_blender render caustic/caustic.toml --out caustic/render
    python benchmarks/caustic_figure.py caustic docs/caustic.png
"""
import os
import sys

from PIL import Image

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def main(folder, out, height=256, gap=8):
    from core.tools import write_atomic
    import io

    pictures = [Image.open(os.path.join(folder, name)).convert("RGB") for name in ("target.png", "caustic.png")]
    render = os.path.join(folder, "render", "render.png")
    if os.path.exists(render):
        pictures.append(Image.open(render).convert("RGB"))
    pictures = [p.resize((round(p.width * height / p.height), height), Image.LANCZOS) for p in pictures]
    width = sum(p.width for p in pictures) + gap * (len(pictures) - 1)
    figure = Image.new("RGB", (width, height), (255, 255, 255))
    x = 0
    for picture in pictures:
        figure.paste(picture, (x, 0))
        x += picture.width + gap
    data = io.BytesIO()
    figure.save(data, format="PNG", optimize=True)
    write_atomic(out, data.getvalue())
    print(f"{out}: {width} x {height}")


if __name__ == "__main__":
    main(*sys.argv[1:3])
