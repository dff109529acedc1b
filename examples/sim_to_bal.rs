//! Writes a simulated aerial block as a BAL problem (same cameras, points and observations;
//! the Snavely camera with k1 = k2 = 0 is the photogrammetric camera without distortion), so
//! that Ceres and isopipe can be timed on the aerial topology in one run.
//! Starting values: DG poses from the noisy POS with the nominal mounting, DG points.
//!
//!   cargo run --release --example sim_to_bal -- PRESET OUT.txt [TIE_SPACING_M]
use std::io::Write;

use isopipe::dg::{intersect_all, poses_from_pos};
use isopipe::geometry::{log_so3, Vec3};
use isopipe::simulate::{simulate, BlockSpec};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let name = args.next().unwrap_or("scale1000".into());
    let out = args.next().unwrap_or("/tmp/aerial.bal.txt".into());
    let mut spec = BlockSpec::preset(&name).ok_or_else(|| anyhow::anyhow!("unknown preset"))?;
    if let Some(s) = args.next() {
        spec.tie_spacing_m = s.parse()?;
    }
    let sim = simulate(&spec);
    let block = sim.block(spec.image_noise_px, spec.pos_position_sigma_m, spec.pos_attitude_sigma_arcsec)?;
    let bs = Vec3::from(spec.nominal_boresight_deg.map(f64::to_radians));
    let poses = poses_from_pos(&block, &[(Vec3::from(spec.nominal_lever_arm_m), bs)]);
    let pts = intersect_all(&block, &block.cameras, &poses);
    let cam = block.camera();
    let f_px = cam.focal_mm / cam.pixel_size_mm;
    let keep: Vec<Option<usize>> = {
        let mut n = 0;
        pts.iter()
            .map(|p| {
                p.as_ref().map(|_| {
                    n += 1;
                    n - 1
                })
            })
            .collect()
    };
    let obs: Vec<_> = block.observations.iter().filter(|o| keep[o.point].is_some()).collect();
    let mut w = std::io::BufWriter::new(std::fs::File::create(&out)?);
    writeln!(w, "{} {} {}", poses.len(), pts.iter().flatten().count(), obs.len())?;
    for o in &obs {
        let (x, y) = cam.photo_from_pixel(o.col_px, o.row_px);
        writeln!(w, "{} {} {:e} {:e}", o.image, keep[o.point].unwrap(), x / cam.pixel_size_mm, y / cam.pixel_size_mm)?;
    }
    for p in &poses {
        let r = p.cam_to_ground.transpose();
        let aa = log_so3(&r);
        let t = -(r * p.center_m);
        for v in [aa[0], aa[1], aa[2], t[0], t[1], t[2], f_px, 0.0, 0.0] {
            writeln!(w, "{v:e}")?;
        }
    }
    for p in pts.iter().flatten() {
        for v in p.position_m {
            writeln!(w, "{v:e}")?;
        }
    }
    eprintln!("{out}: {} cameras, {} points, {} observations", poses.len(), pts.iter().flatten().count(), obs.len());
    Ok(())
}
