#!/usr/bin/env python3
"""COLMAP (pycolmap, CPU) structure from motion on the brighton_beach frames, to stand beside
`isopipe init --images DIR && isopipe run` on the same frames (issue #19).

extract_features (SIFT, CPU) -> match_exhaustive (18 frames: 153 pairs) -> incremental_mapping.
Feature settings follow ../shared/peers/colmap_pipeline_bench.py: max_image_size 3200,
max_num_features 8192, first_octave -1 (its default and COLMAP's), SIMPLE_RADIAL single camera,
2 threads. The mapper uses no pose priors (use_prior_position = False, pycolmap's default):
plain self-calibrating SfM in an arbitrary frame and scale, no georeference.

Usage: python benches/brighton_colmap_sfm.py IMAGE_DIR WORK_DIR [--threads 2] [--max-size 3200]
       [--max-features 8192] [--first-octave -1]
Prints per-stage wall time, registered images, 3D points, observations, mean reprojection
error, mean track length, the self-calibrated camera, and per image the rotation angle about
the vertical of its camera relative to the first frame (to check isopipe's "POS heading
disagrees with the image content by about 180°" warning independently of any POS).
"""
import argparse
import os
import shutil
import time

import numpy as np
import pycolmap


def load():
    return f"load {' '.join(open('/proc/loadavg').read().split()[:3])}"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("image_dir")
    ap.add_argument("work_dir")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--max-size", type=int, default=3200)
    ap.add_argument("--max-features", type=int, default=8192)
    ap.add_argument("--first-octave", type=int, default=-1)
    args = ap.parse_args()
    print(f"pycolmap {pycolmap.__version__}; {load()}")
    if os.path.exists(args.work_dir):
        shutil.rmtree(args.work_dir)
    os.makedirs(args.work_dir)
    db = os.path.join(args.work_dir, "database.db")
    sparse = os.path.join(args.work_dir, "sparse")
    os.makedirs(sparse)
    names = sorted(f for f in os.listdir(args.image_dir) if f.lower().endswith((".jpg", ".jpeg")))
    t_all = time.perf_counter()

    eo = pycolmap.FeatureExtractionOptions()
    eo.max_image_size = args.max_size
    eo.num_threads = args.threads
    eo.sift.max_num_features = args.max_features
    eo.sift.first_octave = args.first_octave
    ro = pycolmap.ImageReaderOptions()
    ro.camera_model = "SIMPLE_RADIAL"
    t0 = time.perf_counter()
    pycolmap.extract_features(db, args.image_dir, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=ro, extraction_options=eo, device=pycolmap.Device.cpu)
    t_ext = time.perf_counter() - t0
    d = pycolmap.Database.open(db)
    print(f"extract_features: {t_ext:.2f} s, {len(names)} images, {d.num_keypoints()} keypoints "
          f"({args.threads} threads, max_image_size {args.max_size}, max_num_features "
          f"{args.max_features}, first_octave {args.first_octave}); pose priors in db: "
          f"{d.num_pose_priors()}; {load()}")
    d.close()

    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = args.threads
    t0 = time.perf_counter()
    pycolmap.match_exhaustive(db, matching_options=mo, device=pycolmap.Device.cpu)
    t_match = time.perf_counter() - t0
    d = pycolmap.Database.open(db)
    print(f"match_exhaustive: {t_match:.2f} s, {d.num_matched_image_pairs()} pairs matched, "
          f"{d.num_verified_image_pairs()} verified (incl. geometric verification); {load()}")
    d.close()

    po = pycolmap.IncrementalPipelineOptions()
    po.num_threads = args.threads
    t0 = time.perf_counter()
    recs = pycolmap.incremental_mapping(db, args.image_dir, sparse, options=po)
    t_map = time.perf_counter() - t0
    t_total = time.perf_counter() - t_all
    print(f"incremental_mapping: {t_map:.2f} s, {len(recs)} model(s) "
          f"(use_prior_position {po.use_prior_position}, multiple_models {po.multiple_models}); {load()}")
    for idx, r in sorted(recs.items()):
        print(f"model {idx}: registered images {r.num_reg_images()} / {len(names)}, "
              f"3D points {r.num_points3D()}, observations {r.compute_num_observations()}, "
              f"mean reprojection error {r.compute_mean_reprojection_error():.4f} px, "
              f"mean track length {r.compute_mean_track_length():.4f}, "
              f"mean observations per registered image {r.compute_mean_observations_per_reg_image():.1f}")
        for cid, c in r.cameras.items():
            print(f"  camera {cid}: {c.model_name} {c.width}x{c.height} params "
                  f"{np.round(c.params, 6).tolist()}")
        reg = {r.images[i].name: r.images[i] for i in r.reg_image_ids()}
        missing = [n for n in names if n not in reg]
        print(f"  not registered: {missing}")
        # Relative rotation about the block's mean viewing direction: the mean viewing direction
        # of nadir frames is the "vertical" of the arbitrary SfM frame; each camera's x axis
        # (image rows' direction) is projected onto the plane normal to it.
        ims = [reg[n] for n in names if n in reg]
        rot = [im.cam_from_world().rotation.matrix() for im in ims]
        up = np.mean([R[2] for R in rot], axis=0)
        up /= np.linalg.norm(up)

        def xdir(R):
            v = R[0] - up * (R[0] @ up)
            return v / np.linalg.norm(v)

        x0 = xdir(rot[0])
        line = []
        for im, R in zip(ims, rot):
            x = xdir(R)
            ang = np.degrees(np.arctan2(np.cross(x0, x) @ up, x0 @ x))
            line.append(f"{im.name[4:8]}:{ang:+.0f}")
        print("  camera x axis about the mean viewing direction, relative to the first frame (deg): "
              + " ".join(line))
    print(f"total wall time (extract + match + map): {t_total:.2f} s")


if __name__ == "__main__":
    main()
