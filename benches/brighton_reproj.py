#!/usr/bin/env python3
"""Reprojection statistics of a COLMAP model folder (cameras/images/points3D .txt or .bin),
computed one way for every model so that COLMAP's own reconstruction and isopipe's COLMAP
export (work/report/export/colmap) are measured with the same definitions:

  COLMAP's "mean reprojection error" (Reconstruction.compute_mean_reprojection_error after
                 update_point_3d_errors): the mean over 3D points of each point's mean
                 |projected - observed| (checked: equal to recomputing it that way)
  mean_norm_px   mean over observations of |projected - observed|
  rms_coord_px   sqrt(mean over observations of (dx^2 + dy^2) / 2), i.e. RMS per image
                 coordinate (the definition of isopipe's "residual RMS (px)")
  rms_norm_px    sqrt(mean of dx^2 + dy^2)
  median / p95 / max of |residual|, and how many observations exceed 3 / 10 px

Usage: python brighton_reproj.py MODEL_DIR [MODEL_DIR ...]
"""
import sys

import numpy as np
import pycolmap


def stats(model_dir):
    r = pycolmap.Reconstruction(model_dir)
    res = []
    failed = 0
    for pid, p in r.points3D.items():
        for el in p.track.elements:
            im = r.images[el.image_id]
            uv = im.project_point(p.xyz)
            if uv is None:
                failed += 1
                continue
            res.append(np.asarray(uv).ravel() - np.asarray(im.points2D[el.point2D_idx].xy).ravel())
    res = np.array(res)
    n = np.linalg.norm(res, axis=1)
    r.update_point_3d_errors()
    print(f"model {model_dir}")
    print(f"  registered images {r.num_reg_images()} / {r.num_images()}, 3D points {r.num_points3D()}, "
          f"observations {r.compute_num_observations()}, mean track length {r.compute_mean_track_length():.3f}")
    print(f"  pycolmap compute_mean_reprojection_error: {r.compute_mean_reprojection_error():.4f} px")
    print(f"  own projection of {len(res)} observations ({failed} not projectable): "
          f"mean_norm {n.mean():.4f} px, rms_coord {np.sqrt((res ** 2).mean()):.4f} px "
          f"(x {np.sqrt((res[:, 0] ** 2).mean()):.4f}, y {np.sqrt((res[:, 1] ** 2).mean()):.4f}), "
          f"rms_norm {np.sqrt((n ** 2).mean()):.4f} px")
    print(f"  |residual| median {np.median(n):.4f}, p95 {np.percentile(n, 95):.4f}, max {n.max():.2f} px; "
          f"> 3 px: {(n > 3).sum()}, > 10 px: {(n > 10).sum()}")
    keep = n <= 3.0
    print(f"  without the {(~keep).sum()} observations > 3 px: mean_norm {n[keep].mean():.4f}, "
          f"rms_coord {np.sqrt((res[keep] ** 2).mean()):.4f} px")
    for cid, c in r.cameras.items():
        print(f"  camera {cid}: {c.model_name} {c.width}x{c.height} params {np.round(c.params, 6).tolist()}")


if __name__ == "__main__":
    for d in sys.argv[1:]:
        stats(d)
