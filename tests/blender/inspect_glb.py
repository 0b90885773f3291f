"""Run by Blender's Python (.venv-blender/bin/python, bpy 5.0.1): import a GLB with Blender's glTF importer and
write what Blender made of it as JSON.

Usage: python inspect_glb.py GLB FPS OUT.json FRAME [FRAME...]
The scene runs at FPS (an integer) before the import, so a key at time t lands on frame t * FPS. OUT.json holds the
armature's bones (names, parent names), the skinned mesh's vertex count, vertex group names and dense weights
(V, groups), the actions' frame ranges, and the evaluated (deformed) vertices (V, 3) at each FRAME, converted back
from Blender's Z-up frame to glTF's Y-up frame.
"""
import json
import sys

import bpy
import numpy as np

path, fps, out_path, frames = sys.argv[1], int(sys.argv[2]), sys.argv[3], [int(f) for f in sys.argv[4:]]
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
scene.render.fps, scene.render.fps_base = fps, 1.0
bpy.ops.import_scene.gltf(filepath=path)

armatures = [o for o in bpy.data.objects if o.type == "ARMATURE"]
skinned = [o for o in bpy.data.objects if o.type == "MESH" and any(m.type == "ARMATURE" for m in o.modifiers)]
mesh = skinned[0]
groups = [g.name for g in mesh.vertex_groups]
weights = np.zeros((len(mesh.data.vertices), len(groups)))
for v in mesh.data.vertices:
    for g in v.groups:
        weights[v.index, g.group] = g.weight

posed = {}
for frame in frames:
    scene.frame_set(frame)
    evaluated = mesh.evaluated_get(bpy.context.evaluated_depsgraph_get())
    data = evaluated.to_mesh()
    world = np.array(evaluated.matrix_world)
    co = np.array([v.co[:] for v in data.vertices]) @ world[:3, :3].T + world[:3, 3]
    posed[str(frame)] = (co[:, [0, 2, 1]] * [1.0, 1.0, -1.0]).tolist()  # Blender (x, y, z) -> glTF (x, z, -y)
    evaluated.to_mesh_clear()

bones = armatures[0].data.bones
with open(out_path, "w") as f:
    json.dump(
        {
            "armatures": len(armatures),
            "bones": [b.name for b in bones],
            "bone_parents": [b.parent.name if b.parent else None for b in bones],
            "skinned_meshes": len(skinned),
            "vertices": len(mesh.data.vertices),
            "vertex_groups": groups,
            "weights": weights.tolist(),
            "actions": [[a.name, *a.frame_range] for a in bpy.data.actions],
            "posed": posed,
        },
        f,
    )
