"""Build the Blender scene templates from code: ``.venv/bin/python blend_templates/build_templates.py``.

Writes ``studio.blend`` next to this script (or into ``--out-dir``): an empty scene turned into the polysense
studio by :func:`polysense.generator.studio_template.build_studio`, saved compressed and without UI so the
file stays small and reviewable as the code above. Rerun it whenever ``studio_template.py`` changes (bump
``STUDIO_VERSION`` there: the adapter ignores a template with another version and builds the studio in code).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def build_studio_blend(out_path: Path) -> Path:
    """Reset bpy, build the studio, save it to ``out_path`` (compressed); returns the path."""
    import bpy

    from polysense.generator import studio_template

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.name = "PolysenseStudio"
    studio_template.build_studio(bpy, scene)
    bpy.data.orphans_purge(do_local_ids=True, do_linked_ids=True, do_recursive=True)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(out_path), compress=True, copy=False)
    return out_path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", type=Path, default=Path(__file__).resolve().parent)
    args = parser.parse_args(argv)
    path = build_studio_blend(args.out_dir / "studio.blend")
    print(f"wrote {path} ({path.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
