"""The reference for `facecli register`'s speed: read two PLY and two landmark files, TPS warp,
libigl closest point, write the PLY — nothing else (the issue's 1.5x yardstick)."""
import json
import sys

import igl
import numpy as np


def read_ply(path):
    data = open(path, "rb").read()
    end = data.index(b"end_header\n") + 11
    head = data[:end].decode().splitlines()
    nv = int(next(h for h in head if h.startswith("element vertex")).split()[2])
    nf = int(next(h for h in head if h.startswith("element face")).split()[2])
    kinds = {"uchar": "u1", "float": "<f4", "double": "<f8", "int": "<i4"}
    props = [h.split()[1:] for h in head if h.startswith("property") and "list" not in h]
    dt = np.dtype([(name, kinds[kind]) for kind, name in props])
    v = np.frombuffer(data, dt, nv, end)
    f = np.frombuffer(data, np.dtype([("n", "u1"), ("i", "<i4", (3,))]), nf, end + nv * dt.itemsize)
    return np.stack([v["x"], v["y"], v["z"]], 1).astype(float), f["i"].astype(np.int64)


def main(tpl, tlm, scan, slm, out):
    TV, TF = read_ply(tpl)
    SV, SF = read_ply(scan)
    A = np.array(json.load(open(tlm))["points"])
    B = np.array(json.load(open(slm))["points"])
    K = np.linalg.norm(A[:, None] - A[None], axis=2)
    P = np.hstack([np.ones((9, 1)), A])
    M = np.block([[K, P], [P.T, np.zeros((4, 4))]])
    sol = np.linalg.solve(M, np.vstack([B, np.zeros((4, 3))]))
    W = sol[9:][0] + TV @ sol[9:][1:] + np.linalg.norm(TV[:, None] - A[None], axis=2) @ sol[:9]
    _, _, C = igl.point_mesh_squared_distance(W, SV, SF)
    head = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(C)}\nproperty double x\nproperty double y\nproperty double z\nelement face {len(TF)}\nproperty list uchar int vertex_indices\nend_header\n"
    face = np.empty(len(TF), np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    face["n"], face["i"] = 3, TF
    with open(out, "wb") as f:
        f.write(head.encode())
        f.write(C.astype("<f8").tobytes())
        f.write(face.tobytes())


if __name__ == "__main__":
    main(*sys.argv[1:6])
