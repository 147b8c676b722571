#!/usr/bin/env python3
"""Peer of `texpro-flow bench optimize`: the time of one gradient step of
Mitsuba 3 on the same scene (not a test).

The scene comes from `texpro-flow bench optimize --mesh M --export DIR`:
`DIR/scene.json` gives the cameras, the adaptive room (floor and four grey
diffuse walls), the five area lights with their radiances, and per part an
OBJ (UVs already scaled) and the maps of its material. Each part gets a
textured principled BSDF (base colour, roughness, metallic bitmaps under a
normal map); the room is two-sided diffuse; the integrator is `prb` with
`max_depth = 3` (light -> wall -> object -> camera: the two bounces the
texpro-flow renderer has).

One step: render every view, an L1 loss against a reference rendered once
beforehand (the starting maps perturbed), `dr.backward` into the base
colour, roughness and metallic textures of every part and every light's
radiance, and an Adam update. The first step (JIT compilation and kernel
caching) is reported apart; the median of the following ones is the figure.

    python3 -m venv /tmp/venv-mitsuba && /tmp/venv-mitsuba/bin/pip install mitsuba
    apt-get install -y libllvm19          # for the llvm_ad_rgb variant
    texpro-flow bench optimize --mesh chair.obj --export /tmp/bench-scene
    /tmp/venv-mitsuba/bin/python benches/peers/mitsuba_iteration.py /tmp/bench-scene --spp 4
"""

import argparse
import json
import os
import statistics
import sys
import time


def look_at(mi, eye, target, up):
    return mi.ScalarTransform4f().look_at(origin=eye, target=target, up=up)


def rectangle(mi, centre, edge_u, edge_v):
    """Mitsuba's rectangle is [-1, 1]^2 in z = 0 facing +z: map it onto
    centre + a edge_u + b edge_v, a, b in [-1/2, 1/2], facing edge_u x edge_v."""
    import numpy as np

    u = np.array(edge_u, dtype=float)
    v = np.array(edge_v, dtype=float)
    n = np.cross(u, v)
    n = n / max(np.linalg.norm(n), 1e-12)
    m = np.eye(4)
    m[:3, 0] = u / 2
    m[:3, 1] = v / 2
    m[:3, 2] = n
    m[:3, 3] = centre
    return mi.ScalarTransform4f(m.tolist())


def room_walls(room):
    """Floor and four walls of the room, as (centre, edge_u, edge_v) facing in."""
    (x0, y0, z0), (x1, y1, z1) = room["min"], room["max"]
    cx, cy, cz = (x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2
    w, h, d = x1 - x0, y1 - y0, z1 - z0
    return [
        ([cx, y0, cz], [0, 0, d], [w, 0, 0]),  # floor, facing +y
        ([cx, cy, z0], [w, 0, 0], [0, h, 0]),  # facing +z
        ([cx, cy, z1], [0, h, 0], [w, 0, 0]),  # facing -z
        ([x0, cy, cz], [0, h, 0], [0, 0, d]),  # facing +x
        ([x1, cy, cz], [0, 0, d], [0, h, 0]),  # facing -x
    ]


def build_scene(mi, root, doc, spp):
    scene = {"type": "scene", "integrator": {"type": "prb", "max_depth": 3}}
    for k, cam in enumerate(doc["cameras"]):
        scene[f"camera_{k}"] = {
            "type": "perspective",
            "fov": cam["fov_y_deg"],
            "fov_axis": "y",
            "to_world": look_at(mi, cam["eye"], cam["target"], cam["up"]),
            "sampler": {"type": "independent", "sample_count": spp},
            "film": {
                "type": "hdrfilm",
                "width": cam["width"],
                "height": cam["height"],
                "rfilter": {"type": "box"},
                "pixel_format": "rgb",
            },
        }
    grey = doc["room"]["albedo"]
    for k, (c, u, v) in enumerate(room_walls(doc["room"])):
        scene[f"room_{k}"] = {
            "type": "rectangle",
            "to_world": rectangle(mi, c, u, v),
            "bsdf": {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": grey}}},
        }
    for light in doc["lights"]:
        scene[f"light_{light['name']}"] = {
            "type": "rectangle",
            "to_world": rectangle(mi, light["centre"], light["edge_u"], light["edge_v"]),
            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": light["radiance"]}},
        }
    for k, part in enumerate(doc["parts"]):
        maps = part["maps"]

        def bitmap(key, raw):
            return {
                "type": "bitmap",
                "filename": os.path.join(root, maps[key]),
                "raw": raw,
                "filter_type": "bilinear",
                "wrap_mode": "repeat",
            }

        scene[f"part_{k}"] = {
            "type": "obj",
            "filename": os.path.join(root, part["obj"]),
            "face_normals": False,
            "bsdf": {
                "type": "normalmap",
                "normalmap": bitmap("normal", True),
                "bsdf": {
                    "type": "principled",
                    "base_color": bitmap("basecolor", False),
                    "roughness": bitmap("roughness", True),
                    "metallic": bitmap("metallic", True),
                },
            },
        }
    return mi.load_dict(scene)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", help="folder written by `texpro-flow bench optimize --export`")
    ap.add_argument("--spp", type=int, default=4, help="samples per pixel of each render")
    ap.add_argument("--steps", type=int, default=6, help="timed steps after the first")
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--lr", type=float, default=0.01)
    args = ap.parse_args()

    import drjit as dr
    import mitsuba as mi

    mi.set_variant(args.variant)
    with open(os.path.join(args.scene, "scene.json")) as f:
        doc = json.load(f)
    t0 = time.perf_counter()
    scene = build_scene(mi, args.scene, doc, args.spp)
    load_s = time.perf_counter() - t0
    sensors = scene.sensors()
    params = mi.traverse(scene)
    keys = [k for k in params.keys() if k.endswith((".base_color.data", ".roughness.data", ".metallic.data"))]
    keys += [k for k in params.keys() if k.startswith("light_") and k.endswith("radiance.value")]

    # References: the scene as exported; the fit starts from its maps darkened
    # and roughened a little, so the loss and its gradient are not zero.
    refs = [mi.render(scene, sensor=s, spp=args.spp, seed=1000 + i) for i, s in enumerate(sensors)]
    dr.eval(refs)
    for k in keys:
        if k.endswith(".data"):
            params[k] = dr.clip(params[k] * 0.9 + 0.05, 0.0, 1.0)
    params.update()
    opt = mi.ad.Adam(lr=args.lr)
    for k in keys:
        opt[k] = params[k]
    params.update(opt)

    times = []
    losses = []
    for step in range(args.steps + 1):
        t = time.perf_counter()
        total = 0.0
        for i, s in enumerate(sensors):
            img = mi.render(scene, params, sensor=s, spp=args.spp, seed=step * 97 + i)
            loss = dr.mean(dr.abs(img - refs[i]), axis=None)
            dr.backward(loss)
            total += float(loss.array[0]) if hasattr(loss, "array") else float(loss)
        opt.step()
        for k in keys:
            if k.endswith(".data"):
                opt[k] = dr.clip(opt[k], 0.0, 1.0)
        params.update(opt)
        dr.sync_thread()
        times.append(time.perf_counter() - t)
        losses.append(total)
    cam = doc["cameras"][0]
    print(
        f"mitsuba {mi.__version__} {args.variant}: {len(doc['parts'])} parts, {len(sensors)} views at "
        f"{cam['width']}x{cam['height']}, {args.spp} spp, prb max_depth 3, {len(keys)} parameter arrays"
    )
    print(f"  scene load {load_s:.2f} s; first step (JIT) {times[0] * 1000:.0f} ms")
    rest = [t * 1000 for t in times[1:]]
    print(
        f"  per gradient step: median {statistics.median(rest):.0f} ms over {len(rest)} steps "
        f"({', '.join(f'{t:.0f}' for t in rest)} ms)"
    )
    print(f"  loss {losses[0]:.4f} -> {losses[-1]:.4f}; threads {dr.thread_count() if hasattr(dr, 'thread_count') else '?'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
