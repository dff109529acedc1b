#!/usr/bin/env python3
"""isopipe's COLMAP export (work/report/export/colmap) vs the ISO adjustment it comes from:
which exported observations did ISO reject, and what are the reprojection figures, in COLMAP's
definitions, on the observations ISO kept? Point ids in points3D.txt follow the row order of
iso/method1/points.csv (asserted by coordinates).

Usage: python benches/brighton_export_check.py WORKSPACE   (e.g. /tmp/brt/work)
"""
import csv
import json
import sys

import numpy as np
import pycolmap

w = sys.argv[1].rstrip("/") + "/"
r = pycolmap.Reconstruction(w + "report/export/colmap")
rows = list(csv.DictReader(open(w + "iso/method1/points.csv")))
rej = {(x["image"], x["point"]) for x in json.load(open(w + "iso/method1/result.json"))["rejected"]}
n_rej = big = big_rej = longer = 0
worst = (0.0, None)
kept_res, point_means = [], []
for pid, p in r.points3D.items():
    row = rows[pid - 1]
    assert np.allclose(p.xyz, [float(row["x"]), float(row["y"]), float(row["z"])], atol=1e-3)
    longer += p.track.length() != int(row["rays"])
    kept_norms = []
    for el in p.track.elements:
        im = r.images[el.image_id]
        d = np.asarray(im.project_point(p.xyz)).ravel() - np.asarray(im.points2D[el.point2D_idx].xy).ravel()
        e = np.linalg.norm(d)
        isrej = (im.name, row["point"]) in rej
        n_rej += isrej
        big += e > 3
        big_rej += e > 3 and isrej
        if e > worst[0]:
            worst = (e, (im.name, row["point"], "ISO-rejected" if isrej else "kept by ISO"))
        if not isrej:
            kept_res.append(d)
            kept_norms.append(e)
    if kept_norms:
        point_means.append(np.mean(kept_norms))
kept_res = np.array(kept_res)
print(f"export observations {r.compute_num_observations()}, ISO rays {sum(int(x['rays']) for x in rows)}; "
      f"export observations that ISO rejected: {n_rej}; observations > 3 px: {big}, of which ISO-rejected: "
      f"{big_rej}; points whose export track is longer than their ISO rays: {longer}; "
      f"worst {worst[0]:.1f} px {worst[1]}")
print(f"on the {len(kept_res)} observations ISO kept: COLMAP-style mean reprojection error (mean over points "
      f"of the per-point mean |residual|) {np.mean(point_means):.4f} px; mean |residual| "
      f"{np.linalg.norm(kept_res, axis=1).mean():.4f} px; RMS per coordinate {np.sqrt((kept_res ** 2).mean()):.4f} px "
      f"(x {np.sqrt((kept_res[:, 0] ** 2).mean()):.4f}, y {np.sqrt((kept_res[:, 1] ** 2).mean()):.4f})")
