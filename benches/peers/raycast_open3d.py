#!/usr/bin/env python3
"""Casts the rays of `texpro-flow bench raycast --export DIR` with Open3D's
RaycastingScene (Embree) and prints the same figures, so the two ray casters
are measured side by side on identical rays.

    python3 -m venv /tmp/o3d && /tmp/o3d/bin/pip install open3d numpy
    apt-get install libusb-1.0-0          # Open3D's wheel links it
    /tmp/o3d/bin/python benches/peers/raycast_open3d.py DIR [--passes 5]

DIR holds `mesh.bin` (texpro's mesh file: magic, version, counts, positions,
normals, uvs, triangles, ...), `rays.bin` (per ray six little-endian float32:
origin, unit direction) and `hits.bin` (texpro's hit triangle per ray, uint32,
0xffffffff for a miss), all written by the Rust benchmark.
"""

import argparse
import struct
import time

import numpy as np
import open3d as o3d


def read_mesh(path):
    data = open(path, "rb").read()
    if data[:8] != b"TXPMESH\0":
        raise SystemExit(f"{path}: not a texpro mesh file")
    version, v, t, _parts = struct.unpack_from("<4I", data, 8)
    if version != 1:
        raise SystemExit(f"{path}: mesh file version {version}, expected 1")
    at = 24
    positions = np.frombuffer(data, "<f4", 3 * v, at).reshape(v, 3)
    at += 12 * v * 2 + 8 * v  # positions, normals, uvs
    triangles = np.frombuffer(data, "<u4", 3 * t, at).reshape(t, 3)
    return positions, triangles


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dir")
    parser.add_argument("--passes", type=int, default=5)
    args = parser.parse_args()

    positions, triangles = read_mesh(f"{args.dir}/mesh.bin")
    rays = np.fromfile(f"{args.dir}/rays.bin", dtype="<f4").reshape(-1, 6)
    ours = np.fromfile(f"{args.dir}/hits.bin", dtype="<u4")

    start = time.perf_counter()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(positions)),
        o3d.core.Tensor(np.ascontiguousarray(triangles)),
    )
    rays_tensor = o3d.core.Tensor(rays)
    # Embree builds its BVH lazily, on the first query: time that separately.
    scene.cast_rays(rays_tensor[:1])
    build = time.perf_counter() - start

    result = scene.cast_rays(rays_tensor)  # warm-up, and the hits to compare
    fastest = float("inf")
    cpu_start = time.process_time()
    for _ in range(args.passes):
        start = time.perf_counter()
        scene.cast_rays(rays_tensor)
        fastest = min(fastest, time.perf_counter() - start)
    cpu_per_pass = (time.process_time() - cpu_start) / args.passes

    theirs = result["primitive_ids"].numpy()
    t_hit = result["t_hit"].numpy()
    hit = np.isfinite(t_hit)
    same = np.count_nonzero(theirs == ours)
    print(f"mesh        {args.dir}/mesh.bin ({len(triangles)} triangles), Open3D {o3d.__version__}")
    print(f"bvh build   {build * 1e3:.1f} ms (scene + first query)")
    print(f"rays        {len(rays)}, {np.count_nonzero(hit)} hits")
    print(f"trace       {fastest * 1e3:.1f} ms")
    print(
        f"throughput  {len(rays) / fastest / 1e6:.2f} Mrays/s"
        f" ({len(rays) / cpu_per_pass / 1e6:.2f} Mrays per CPU-second)"
    )
    print(f"agreement   {same / len(rays) * 100:.3f}% of rays hit the same triangle as texpro")


if __name__ == "__main__":
    main()
