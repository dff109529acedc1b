"""Verified pairs and inlier matches in a COLMAP database (two_view_geometries), for the
side-by-side front-end benchmark. Usage: colmap_inliers.py DATABASE"""
import sqlite3
import sys

db = sqlite3.connect(sys.argv[1])
rows = [r for (r,) in db.execute("select rows from two_view_geometries")]
print(f"COLMAP two_view_geometries: {len(rows)} pairs, {sum(1 for r in rows if r > 0)} with inliers, "
      f"{sum(rows)} inlier matches")
