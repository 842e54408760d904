"""The FBX reading that runs in a child process: ufbx in, plain NumPy arrays out (an .npz file).

Run as a script (`python fbx_child.py IN.fbx OUT.npz MAX_FRAMES MAX_BYTES`, the bounds from the
parent's limits); it imports only the standard library,
NumPy and ufbx, so it works wherever the parent's interpreter does (ComfyUI's included) without the
pack on its path. ufbx 0.0.5's Python binding crashes the interpreter on some accesses (a root node's
`parent`, indexing a list, freeing a scene), so this process never frees anything (it ends with
os._exit) and reads lists only by iterating them; a crash here is a non-zero exit code for the parent,
never a crash of the parent.

Everything is converted by ufbx to Y up, metres, right-handed (the pack's frame, as glTF). Joints are
the file's bone nodes (LimbNode); their world matrices come from chaining each node's local transform
(ufbx bakes pre/post rotations, pivots, offsets and the rotation order into it) up to the scene root,
for every frame of every animation stack that animates something (a take without curves, like the
FBX SDK's bind-pose 'Take 001', is no clip, as in Blender), so the parent only has to take them apart. The rest pose
is the bind pose (skin clusters, then bind Pose elements) where the file has one. Exit codes: 0 written, 3 the file could not be read (message on stderr), 4 no ufbx, 5 a stack over
the bounds (JSON on stderr: stack, frames, joints), before anything is sampled.
"""

from __future__ import annotations

import gc
import json
import math
import os
import sys

import numpy as np


_KEEP: list = []
_BOUNDS = {"frames": math.inf, "bytes": math.inf}  # set from the parent's limits (argv)


class TooBig(Exception):
    """A stack longer than the parent's frame / memory limits: reported, nothing sampled."""

    def __init__(self, stack: str, frames: float, joints: int):
        super().__init__(stack)
        self.info = {"stack": stack, "frames": frames if math.isfinite(frames) else 1e300, "joints": joints}


def _mat(m) -> np.ndarray:
    """ufbx Matrix (4 columns of Vec3, affine) -> 4x4."""
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = m.c0, m.c1, m.c2, m.c3
    return out


def _trs(t) -> np.ndarray:
    """ufbx Transform (translation, quaternion x,y,z,w, scale) -> 4x4 T R S."""
    x, y, z, w = t.rotation
    n = math.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = r * np.asarray(t.scale, np.float64)[None, :]
    m[:3, 3] = t.translation
    return m


def _nodes(scene):
    """Every node as a dict of what is needed (read once, by iterating: indexing the list crashes)."""
    out = []
    for n in scene.nodes:
        root = bool(n.is_root)
        out.append({
            "id": int(n.element_id), "name": str(n.name), "root": root,
            "parent": None if root else int(n.parent.element_id),
            "bone": n.attrib_type == _ufbx().ElementType.BONE,
            "local": _trs(n.local_transform), "node": n,
            "inherit": int(n.inherit_mode),
        })
    return out


def _ufbx():
    import ufbx

    return ufbx


def _chain_worlds(nodes, order, locals_of) -> dict:
    """World matrices by chaining local ones from the scene root down (parents before children)."""
    world = {}
    for k in order:
        nd = nodes[k]
        loc = locals_of(nd)
        world[nd["id"]] = loc if nd["root"] else world[nd["parent"]] @ loc
    return world


def _bind_worlds(scene) -> dict:
    """Node id -> world matrix at bind time, from the skins' clusters, then the bind poses.

    Blender writes its current pose as the nodes' transforms and the rest pose only here."""
    out = {}
    for skin in scene.skin_deformers:
        _KEEP.append(skin)
        for cl in skin.clusters:
            bone = cl.bone_node
            _KEEP.extend([cl, bone])
            if bone is not None:
                out.setdefault(int(bone.element_id), _mat(cl.bind_to_world))
    for pose in scene.poses:
        _KEEP.append(pose)
        if not pose.is_bind_pose:
            continue
        for bp in pose.bone_poses:
            node = bp.bone_node
            _KEEP.extend([bp, node])
            out.setdefault(int(node.element_id), _mat(bp.bone_to_world))
    return out


def _rigid_joint(mesh, joint_ids: dict, nodes: list, index: dict):
    """(joint, mesh node's geometry-to-world) for an unskinned mesh under a bone, else None."""
    for inst in mesh.instances:
        _KEEP.append(inst)
        p = None if inst.is_root else int(inst.parent.element_id)
        while p is not None and p not in joint_ids:
            p = nodes[index[p]]["parent"]
        if p is not None:
            return joint_ids[p], _mat(inst.geometry_to_world)
    return None


def _meshes(scene, joint_ids: dict, base_dir: str, nodes: list, index: dict, rest: dict) -> tuple[list, list]:
    """Skinned meshes as arrays: vertices in world bind space, triangles, up to 8 influences, colour.

    An unskinned mesh under a bone is bound rigidly to it (as glTF's reader does); others (a bone
    display shape, a prop beside the rig) are not part of the character and are left out."""
    out, notes = [], []
    for mesh in scene.meshes:
        _KEEP.append(mesh)
        name = str(mesh.name)
        skins = list(mesh.skin_deformers)
        _KEEP.append(skins)
        pos = np.array([tuple(v) for v in mesh.vertices], np.float64).reshape(-1, 3)
        nv = len(pos)
        g2w, infl = None, [[] for _ in range(nv)]
        bind = {}
        if not skins:
            rj = _rigid_joint(mesh, joint_ids, nodes, index)
            if rj is None:
                continue
            j, g2w = rj
            infl = [[(1.0, j)] for _ in range(nv)]
            bind[j] = rest[next(nd["id"] for nd in nodes if nd["bone"] and joint_ids.get(nd["id"]) == j)]
        for cl in (skins[0].clusters if skins else ()):
            bone = cl.bone_node
            _KEEP.extend([cl, bone])
            if bone is None or int(bone.element_id) not in joint_ids:
                continue
            j = joint_ids[int(bone.element_id)]
            bind[j] = _mat(cl.bind_to_world)
            if g2w is None:
                g2w = _mat(cl.geometry_to_world)
            for vi, w in zip(cl.vertices, cl.weights):
                if w > 0 and vi < nv:
                    infl[vi].append((float(w), j))
        if g2w is None:
            notes.append(f"mesh {name!r}: its skin binds no bone; left out")
            continue
        K = max(1, min(8, max((len(x) for x in infl), default=1)))
        jn = np.zeros((nv, K), np.int64)
        wt = np.zeros((nv, K))
        for vi, lst in enumerate(infl):
            lst.sort(reverse=True)
            for k, (w, j) in enumerate(lst[:K]):
                jn[vi, k], wt[vi, k] = j, w
        pos = pos @ g2w[:3, :3].T + g2w[:3, 3]
        # Corners -> (vertex, uv) pairs, so a seam gets two vertices; triangles by fans.
        vidx = np.fromiter(mesh.vertex_indices, np.int64)
        uv_attr = mesh.vertex_uv
        has_uv = bool(uv_attr.exists)
        uvi = np.fromiter(uv_attr.indices, np.int64) if has_uv else np.zeros_like(vidx)
        faces = [(int(f.index_begin), int(f.num_indices)) for f in mesh.faces]
        fmat = np.fromiter(mesh.face_material, np.int64) if len(mesh.face_material) else np.zeros(len(faces), np.int64)
        mats = [_material(m, base_dir, notes) for m in mesh.materials] or [((0.8, 0.8, 0.8, 1.0), None)]
        uvs_all = np.array([tuple(v) for v in uv_attr.values], np.float64).reshape(-1, 2) if has_uv else None
        for mi, (colour, tex) in enumerate(mats):
            tri = []
            for (b, n), fm in zip(faces, fmat):
                if (fm if fm < len(mats) else 0) != mi or n < 3:
                    continue
                tri.extend((b, b + i, b + i + 1) for i in range(1, n - 1))
            if not tri:
                continue
            corners = np.asarray(tri, np.int64).reshape(-1)
            key = vidx[corners] * (int(uvi.max()) + 1 if len(uvi) else 1) + uvi[corners]
            uniq, inv = np.unique(key, return_inverse=True)
            first = np.zeros(len(uniq), np.int64)
            first[inv] = corners
            v_of = vidx[first]
            part = {"name": name if len(mats) == 1 else f"{name}.{mi}", "vertices": pos[v_of],
                    "faces": inv.reshape(-1, 3), "joints": jn[v_of], "weights": wt[v_of],
                    "color": np.asarray(colour, np.float64),
                    "bind_joints": np.asarray(sorted(bind), np.int64),
                    "bind": np.array([bind[j] for j in sorted(bind)]).reshape(-1, 4, 4)}
            if has_uv and tex is not None:
                uv = uvs_all[uvi[first]]
                part["uvs"] = np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1)  # FBX V up -> image rows down
                part["texture"] = tex
            out.append(part)
    return out, notes


def _material(m, base_dir: str, notes: list):
    """(base colour RGBA, texture file bytes or None) from the PBR view ufbx makes of any material."""
    c = m.pbr.base_color
    rgb = tuple(c.value_vec4)[:3] if c.has_value else tuple(m.fbx.diffuse_color.value_vec4)[:3]
    f = m.pbr.base_factor
    k = float(f.value_vec4[0]) if f.has_value else 1.0
    alpha = 1.0
    colour = tuple(min(max(float(x) * k, 0.0), 1.0) for x in rgb) + (alpha,)
    tex = c.texture if c.texture is not None else m.fbx.diffuse_color.texture
    data = None
    if tex is not None:
        content = bytes(tex.content)
        if content:
            data = content
        else:
            for cand in (str(tex.relative_filename), os.path.basename(str(tex.filename).replace("\\", "/"))):
                p = os.path.realpath(os.path.join(base_dir, cand.replace("\\", "/"))) if cand else ""
                if p and p.startswith(os.path.realpath(base_dir) + os.sep) and os.path.isfile(p):
                    with open(p, "rb") as fh:
                        data = fh.read()
                    break
            if data is None:
                notes.append(f"material {str(m.name)!r}: texture {str(tex.filename)!r} not embedded nor found "
                             "beside the file; its base colour is used")
    return colour, (np.frombuffer(data, np.uint8) if data else None)


def _peak_rss_kb() -> int:
    """This process's peak RSS (Linux VmHWM; getrusage would count the parent's pages before exec)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def _hierarchy(nodes: list, index: dict) -> tuple[list, list, dict, list, list]:
    """(every node parents first, the bone nodes, bone id -> joint, joint parents, the bones and their
    ancestors: what the joints' world transforms depend on)."""
    kids: dict = {None: []}
    for k, nd in enumerate(nodes):
        kids.setdefault(nd["parent"], []).append(k)
    order, stack = [], list(reversed(kids[None]))
    while stack:  # depth first, children in file order: a chain stays together (as glTF and Blender list it)
        k = stack.pop()
        order.append(k)
        stack.extend(reversed(kids.get(nodes[k]["id"], [])))
    joints = [k for k in order if nodes[k]["bone"]]
    joint_ids = {nodes[k]["id"]: j for j, k in enumerate(joints)}
    parents, needed = [], set()
    for k in joints:
        p = nodes[k]["parent"]
        while p is not None and p not in joint_ids:
            p = nodes[index[p]]["parent"]
        parents.append(-1 if p is None else joint_ids[p])
        i = k
        while nodes[i]["id"] not in needed:
            needed.add(nodes[i]["id"])
            if nodes[i]["parent"] is None:
                break
            i = index[nodes[i]["parent"]]
    return order, joints, joint_ids, parents, [k for k in order if nodes[k]["id"] in needed]


def _sample_stacks(scene, nodes: list, sub: list, joints: list, fps: float, arrays: dict) -> tuple[list, list]:
    """Joint world matrices at every frame of every stack that animates something (arrays['clipN'])."""
    stacks, static = [], []
    for stack in scene.anim_stacks:
        _KEEP.append(stack)
        layers = list(stack.layers)
        _KEEP.append(layers)
        if not sum(len(layer.anim_props) for layer in layers):
            static.append(str(stack.name))  # a take that animates nothing (the SDK's bind-pose 'Take 001')
            continue
        t0, t1 = float(stack.time_begin), float(stack.time_end)
        span = (t1 - t0) * fps
        n = max(int(math.floor(span + 1e-6)), 0) + 1 if math.isfinite(span) else math.inf
        if not (n <= _BOUNDS["frames"] and n * max(len(joints), 1) * 16 * 8 <= _BOUNDS["bytes"]):
            raise TooBig(str(stack.name), n, len(joints))
        anim = stack.anim
        _KEEP.append(anim)
        frames = np.zeros((n, len(joints), 4, 4))
        for f, t in enumerate(t0 + np.arange(n) / fps):
            w = _chain_worlds(nodes, sub, lambda nd: nd["local"] if nd["root"]
                              else _trs(nd["node"].evaluate_transform(anim, float(t))))
            frames[f] = [w[nodes[k]["id"]] for k in joints]
        arrays[f"clip{len(stacks)}"] = frames
        stacks.append({"name": str(stack.name), "begin": t0, "end": t1, "frames": n})
    return stacks, static


def extract(path: str, out: str) -> None:
    gc.disable()  # the binding's objects crash the cyclic collector; this process is short-lived
    ufbx = _ufbx()
    scene = ufbx.load_file(path, target_axes=ufbx.axes_right_handed_y_up, target_unit_meters=1.0,
                           ignore_missing_external_files=True, load_external_files=False)
    st = scene.settings
    meta = {"version": int(scene.metadata.version), "creator": str(scene.metadata.creator),
            "ascii": bool(scene.metadata.ascii), "unit_meters": float(st.original_unit_meters),
            "up_axis": str(st.original_axis_up.name), "fps": float(st.frames_per_second)}
    nodes = _nodes(scene)
    _KEEP.extend([scene, nodes])  # nothing of ufbx's may be deallocated before os._exit
    index = {nd["id"]: k for k, nd in enumerate(nodes)}
    order, joints, joint_ids, parents, sub = _hierarchy(nodes, index)
    bind = _bind_worlds(scene)
    rest = {}
    for k in order:  # the bind pose where the file has one, else the nodes' own transforms
        nd = nodes[k]
        rest[nd["id"]] = bind.get(nd["id"], nd["local"] if nd["root"] else rest[nd["parent"]] @ nd["local"])
    arrays = {"names": np.array([nodes[k]["name"] for k in joints], dtype=str),
              "parents": np.asarray(parents, np.int64),
              "rest_world": np.array([rest[nodes[k]["id"]] for k in joints]).reshape(-1, 4, 4)}
    # a file without a usable rate (0, negative, not finite) is sampled at 30 fps, and says so to the parent
    fps = meta["fps"] = meta["fps"] if math.isfinite(meta["fps"]) and meta["fps"] > 0 else 30.0
    stacks, static = _sample_stacks(scene, nodes, sub, joints, fps, arrays)
    meshes, notes = _meshes(scene, joint_ids, os.path.dirname(os.path.abspath(path)), nodes, index, rest)
    for mi, m in enumerate(meshes):
        for key in ("vertices", "faces", "joints", "weights", "color", "uvs", "texture", "bind_joints", "bind"):
            if key in m:
                arrays[f"mesh{mi}_{key}"] = m[key]
    meta.update(stacks=stacks, static_stacks=static, meshes=[m["name"] for m in meshes], notes=notes,
                inherit=[nodes[k]["inherit"] for k in joints], peak_rss_kb=_peak_rss_kb())
    arrays["meta"] = np.array(json.dumps(meta))
    tmp = out + ".part"
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, out)


def main(argv: list[str]) -> int:
    if len(argv) > 4:
        _BOUNDS.update(frames=float(argv[3]), bytes=float(argv[4]))
    try:
        extract(argv[1], argv[2])
    except TooBig as e:
        print(json.dumps(e.info), file=sys.stderr)
        return 5
    except ImportError as e:
        print(f"ufbx is not importable: {e}", file=sys.stderr)
        return 4
    except Exception as e:  # ufbx's own errors (UfbxError ...) and anything odd in the file
        print(f"{type(e).__name__}: {e}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.stdout.flush()
    rc = main(sys.argv)
    sys.stderr.flush()
    os._exit(rc)  # never free the scene: ufbx 0.0.5 crashes doing it
