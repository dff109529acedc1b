"""COLMAP (pycolmap, CPU SIFT) on a folder of frames: feature extraction and exhaustive
matching with its geometric verification, then every verified inlier match written as
`image_a,image_b,xa,ya,xb,yb` (COLMAP pixels: origin at the top-left corner of the top-left
pixel, as isopipe's) for `examples/match_truth.rs`.

Usage: colmap_matches.py IMAGE_DIR WORK_DIR OUT_CSV [--max-features 16000] [--threads 2]"""
import argparse
import os
import time

import numpy as np
import pycolmap

ap = argparse.ArgumentParser()
ap.add_argument("image_dir")
ap.add_argument("work_dir")
ap.add_argument("out_csv")
ap.add_argument("--max-features", type=int, default=16000)
ap.add_argument("--threads", type=int, default=2)
ap.add_argument("--max-size", type=int, default=3200)
args = ap.parse_args()
os.makedirs(args.work_dir, exist_ok=True)
db_path = os.path.join(args.work_dir, "colmap.db")
if os.path.exists(db_path):
    os.remove(db_path)
eo = pycolmap.FeatureExtractionOptions()
eo.max_image_size = args.max_size
eo.num_threads = args.threads
eo.sift.max_num_features = args.max_features
ro = pycolmap.ImageReaderOptions()
ro.camera_model = "SIMPLE_RADIAL"
t0 = time.perf_counter()
pycolmap.extract_features(db_path, args.image_dir, camera_mode=pycolmap.CameraMode.SINGLE,
                          reader_options=ro, extraction_options=eo, device=pycolmap.Device.cpu)
t1 = time.perf_counter()
mo = pycolmap.FeatureMatchingOptions()
mo.num_threads = args.threads
pycolmap.match_exhaustive(db_path, matching_options=mo, device=pycolmap.Device.cpu)
t2 = time.perf_counter()
db = pycolmap.Database.open(db_path)
names = {im.image_id: im.name for im in db.read_all_images()}
kps = {i: db.read_keypoints(i) for i in names}
n_pairs = 0
n = 0
with open(args.out_csv, "w") as f:
    f.write("image_a,image_b,xa,ya,xb,yb\n")
    ids = sorted(names)
    for a_i, a in enumerate(ids):
        for b in ids[a_i + 1:]:
            if not db.exists_two_view_geometry(a, b):
                continue
            g = db.read_two_view_geometry(a, b)
            m = np.asarray(g.inlier_matches)
            if len(m) == 0:
                continue
            n_pairs += 1
            ka, kb = kps[a], kps[b]
            for i, j in m:
                n += 1
                f.write(f"{names[a]},{names[b]},{ka[i][0]:.3f},{ka[i][1]:.3f},{kb[j][0]:.3f},{kb[j][1]:.3f}\n")
db.close()
print(f"COLMAP: extract {t1 - t0:.1f} s, exhaustive matching + verification {t2 - t1:.1f} s, "
      f"{n_pairs} verified pairs, {n} inlier matches -> {args.out_csv}")
