//! Feature detection with grid bucketing, and the compact binary feature artifact.
//!
//! Frames are streamed: each is decoded, detected and described, and its pixels dropped
//! before the next is taken (per worker thread), so peak memory is that of one decoded frame
//! per thread plus the (small) feature sets, whatever the number of frames.

use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::FrontendError;
use crate::cv::{self, CvKeypoint, DetectorKind, DetectorParams};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Detector {
    Sift,
    Orb,
    Akaze,
}

impl Detector {
    fn kind(self) -> DetectorKind {
        match self {
            Detector::Sift => DetectorKind::Sift,
            Detector::Orb => DetectorKind::Orb,
            Detector::Akaze => DetectorKind::Akaze,
        }
    }
    fn code(self) -> u8 {
        match self {
            Detector::Sift => 1,
            Detector::Orb => 2,
            Detector::Akaze => 3,
        }
    }
    fn from_code(c: u8) -> Option<Self> {
        match c {
            1 => Some(Detector::Sift),
            2 => Some(Detector::Orb),
            3 => Some(Detector::Akaze),
            _ => None,
        }
    }
    /// Whether descriptors are bit strings compared by Hamming distance (else L2 on bytes).
    pub fn is_binary(self) -> bool {
        !matches!(self, Detector::Sift)
    }
    pub fn descriptor_len(self) -> usize {
        cv::descriptor_len(self.kind())
    }
}

/// Feature detection settings (the `[features]` table).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FeatureConfig {
    /// `"sift"` (default), `"orb"` or `"akaze"`.
    pub detector: Detector,
    /// Keypoints kept per image (default 16000).
    pub max_keypoints: usize,
    /// Bucketing grid over the frame (default 8 × 6): the budget is spread evenly over the
    /// cells, strongest first; budget a cell cannot use goes to the strongest rest.
    pub grid_cols: u32,
    pub grid_rows: u32,
    /// Detect on a copy downscaled so its longer side is at most this (default 1600 px; 0 =
    /// full resolution). Keypoints are returned in full-frame pixels. OpenCV's SIFT doubles the
    /// working copy internally, so 1600 gives a 3200 px scale-space base; on the real DJI block
    /// 1600 gave 3.7× more verified matches than 3200, 4× faster, at 0.62 instead of 0.53 px
    /// ISO reprojection RMS (README, front end).
    pub working_max_dim_px: u32,
    /// SIFT contrast threshold (default 0.02; OpenCV's own default is 0.04).
    pub sift_contrast_threshold: f64,
    /// AKAZE detector threshold (default 0.001).
    pub akaze_threshold: f32,
    /// A frame giving fewer keypoints is detected again with the detector threshold halved,
    /// up to three times (low-contrast frames: near-infrared fields early in the season, water,
    /// haze); default 2000, 0 = never.
    pub min_keypoints: usize,
    /// Memory the stage may use for the frames it works on at once (MiB): fewer frames are
    /// decoded and detected concurrently (each needs about [`FeatureConfig::frame_memory_mb`]),
    /// at least one. Unset (default): one per thread. The results do not depend on it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_memory_mb: Option<u64>,
}

/// Peak memory of one frame in the features stage (bytes): per pixel of the frame (decoded
/// frame and its grey copy) and per pixel of the working copy the detector runs on (its scale
/// space, doubled by SIFT). Fitted to the 4000 × 2250 brighton frames at 1 thread, the stage's
/// peak resident memory: 175 MiB with `working_max_dim_px` 800, 404 MiB with 1600 (797 MiB at 2
/// threads), 801 MiB with 2400; the working copy dominates.
pub const BYTES_PER_FRAME_PIXEL: f64 = 11.0;
pub const BYTES_PER_WORKING_PIXEL: f64 = 228.0;

impl Default for FeatureConfig {
    fn default() -> Self {
        Self {
            detector: Detector::Sift,
            max_keypoints: 16000,
            grid_cols: 8,
            grid_rows: 6,
            working_max_dim_px: 1600,
            sift_contrast_threshold: 0.02,
            akaze_threshold: 0.001,
            min_keypoints: 2000,
            max_memory_mb: None,
        }
    }
}

impl FeatureConfig {
    /// Memory one `width × height` frame needs while its features are detected (MiB), from
    /// [`BYTES_PER_FRAME_PIXEL`] and [`BYTES_PER_WORKING_PIXEL`].
    pub fn frame_memory_mb(&self, width_px: u32, height_px: u32) -> f64 {
        let frame = width_px as f64 * height_px as f64;
        let long = width_px.max(height_px) as f64;
        let scale = if self.working_max_dim_px == 0 { 1.0 } else { (self.working_max_dim_px as f64 / long).min(1.0) };
        (frame * BYTES_PER_FRAME_PIXEL + frame * scale * scale * BYTES_PER_WORKING_PIXEL) / (1 << 20) as f64
    }

    pub fn validate(&self) -> Result<(), FrontendError> {
        if self.max_keypoints == 0 {
            return Err(FrontendError::Config("features.max_keypoints must be > 0".into()));
        }
        if self.grid_cols == 0 || self.grid_rows == 0 {
            return Err(FrontendError::Config("features.grid_cols and grid_rows must be > 0".into()));
        }
        if !(self.sift_contrast_threshold > 0.0) || !(self.akaze_threshold > 0.0) {
            return Err(FrontendError::Config("detector thresholds must be > 0".into()));
        }
        if self.max_memory_mb == Some(0) {
            return Err(FrontendError::Config("features.max_memory_mb must be > 0 (or left out)".into()));
        }
        Ok(())
    }
}

/// One keypoint in full-frame project pixels (`geometry.rs` convention).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Keypoint {
    pub col_px: f32,
    pub row_px: f32,
    /// Diameter of the meaningful neighbourhood, full-frame px.
    pub size_px: f32,
    pub angle_deg: f32,
    pub response: f32,
    /// Colour of the pixel under the keypoint.
    pub rgb: [u8; 3],
}

/// The features of one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Features {
    /// The frame's file name.
    pub image: String,
    pub width_px: u32,
    pub height_px: u32,
    pub detector: Detector,
    pub descriptor_len: usize,
    pub keypoints: Vec<Keypoint>,
    /// `keypoints.len() × descriptor_len` bytes, row per keypoint.
    pub descriptors: Vec<u8>,
}

/// How a frame's detection went: the detector threshold that gave its keypoints (lowered
/// from the configured one for a low-contrast frame).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DetectionInfo {
    pub threshold: f64,
    pub lowered: u32,
}

impl Features {
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }
    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }
    pub fn descriptor(&self, i: usize) -> &[u8] {
        &self.descriptors[i * self.descriptor_len..(i + 1) * self.descriptor_len]
    }
}

/// Grid bucketing: indices of at most `budget` keypoints, strongest first within each cell
/// up to an even share, the rest of the budget to the strongest remaining. `cell_of` maps a
/// keypoint to its cell. Deterministic (ties broken by position in the input).
pub fn bucket(responses: &[f32], cells: &[usize], n_cells: usize, budget: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..responses.len()).collect();
    order.sort_by(|&a, &b| responses[b].total_cmp(&responses[a]).then(a.cmp(&b)));
    if order.len() <= budget {
        return order;
    }
    let quota = (budget / n_cells.max(1)).max(1);
    let mut used = vec![0usize; n_cells.max(1)];
    let mut take = vec![false; responses.len()];
    let mut n = 0;
    for &i in &order {
        if n == budget {
            break;
        }
        let c = cells[i].min(used.len() - 1);
        if used[c] < quota {
            used[c] += 1;
            take[i] = true;
            n += 1;
        }
    }
    for &i in &order {
        if n == budget {
            break;
        }
        if !take[i] {
            take[i] = true;
            n += 1;
        }
    }
    order.into_iter().filter(|&i| take[i]).collect()
}

/// Detects and describes the features of one frame (see [`FeatureConfig`]).
pub fn detect(path: &Path, cfg: &FeatureConfig) -> Result<Features, FrontendError> {
    detect_adaptive(path, cfg).map(|(f, _)| f)
}

/// [`detect`], and which threshold it took: a frame with fewer than `min_keypoints` is
/// detected again with the threshold halved, up to three times (ORB has no such threshold).
pub fn detect_adaptive(path: &Path, cfg: &FeatureConfig) -> Result<(Features, DetectionInfo), FrontendError> {
    cfg.validate()?;
    let adaptive = cfg.min_keypoints > 0 && cfg.detector != Detector::Orb;
    let mut c = cfg.clone();
    let mut lowered = 0;
    loop {
        let f = detect_once(path, &c)?;
        let threshold = match c.detector {
            Detector::Akaze => c.akaze_threshold as f64,
            _ => c.sift_contrast_threshold,
        };
        if !adaptive || f.len() >= cfg.min_keypoints.min(cfg.max_keypoints) || lowered == 3 {
            return Ok((f, DetectionInfo { threshold, lowered }));
        }
        c.sift_contrast_threshold *= 0.5;
        c.akaze_threshold *= 0.5;
        lowered += 1;
    }
}

fn detect_once(path: &Path, cfg: &FeatureConfig) -> Result<Features, FrontendError> {
    let decoded =
        cv::decode_image(path).map_err(|e| FrontendError::Decode { file: path.to_path_buf(), message: e.0 })?;
    let (w, h) = (decoded.grey.width_px, decoded.grey.height_px);
    let long = w.max(h);
    let working = if cfg.working_max_dim_px > 0 && long > cfg.working_max_dim_px {
        let s = cfg.working_max_dim_px as f64 / long as f64;
        let (ww, wh) = (((w as f64 * s).round() as u32).max(1), ((h as f64 * s).round() as u32).max(1));
        Some(cv::resize_grey(&decoded.grey, ww, wh).map_err(|e| FrontendError::opencv(path, e))?)
    } else {
        None
    };
    let img = working.as_ref().unwrap_or(&decoded.grey);
    let (sx, sy) = (img.width_px as f64 / w as f64, img.height_px as f64 / h as f64);
    let params = DetectorParams {
        kind: cfg.detector.kind(),
        sift_contrast_threshold: cfg.sift_contrast_threshold,
        akaze_threshold: cfg.akaze_threshold,
        orb_features: cfg.max_keypoints.saturating_mul(2),
    };
    let raw = cv::detect_keypoints(img, &params).map_err(|e| FrontendError::opencv(path, e))?;
    let (gc, gr) = (cfg.grid_cols as usize, cfg.grid_rows as usize);
    let cells: Vec<usize> = raw
        .iter()
        .map(|k| {
            let c = ((k.x as f64 + 0.5) / img.width_px as f64 * gc as f64).floor().clamp(0.0, gc as f64 - 1.0) as usize;
            let r =
                ((k.y as f64 + 0.5) / img.height_px as f64 * gr as f64).floor().clamp(0.0, gr as f64 - 1.0) as usize;
            r * gc + c
        })
        .collect();
    let responses: Vec<f32> = raw.iter().map(|k| k.response).collect();
    let keep: Vec<CvKeypoint> =
        bucket(&responses, &cells, gc * gr, cfg.max_keypoints).into_iter().map(|i| raw[i]).collect();
    drop(raw);
    let (kps, descriptors, descriptor_len) =
        cv::describe(img, &keep, &params).map_err(|e| FrontendError::opencv(path, e))?;
    let kind = cfg.detector.kind();
    let keypoints = kps
        .iter()
        .map(|k| {
            let (x, y) = cv::keypoint_opencv_px(kind, k, img.width_px, img.height_px);
            let (col, row) = ((x + 0.5) / sx, (y + 0.5) / sy);
            Keypoint {
                col_px: col as f32,
                row_px: row as f32,
                size_px: (k.size as f64 / sx) as f32,
                angle_deg: k.angle_deg,
                response: k.response,
                rgb: decoded.colour_at(col, row),
            }
        })
        .collect();
    let image = path.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    Ok(Features { image, width_px: w, height_px: h, detector: cfg.detector, descriptor_len, keypoints, descriptors })
}

/// Detects all frames in parallel (OpenCV's own threads set to 1), keeping only the features.
pub fn detect_all(frames: &[PathBuf], cfg: &FeatureConfig) -> Result<Vec<Features>, FrontendError> {
    cfg.validate()?;
    cv::set_opencv_threads(1);
    frames.par_iter().map(|f| detect(f, cfg)).collect()
}

/// Detects all frames in parallel and writes each feature set to `out_dir/<file name>.feat`
/// as soon as it is done; returns the artifact paths and keypoint counts in frame order.
pub fn detect_all_to_dir(
    frames: &[PathBuf],
    cfg: &FeatureConfig,
    out_dir: &Path,
) -> Result<Vec<(PathBuf, usize)>, FrontendError> {
    cfg.validate()?;
    cv::set_opencv_threads(1);
    frames
        .par_iter()
        .map(|f| {
            let feats = detect(f, cfg)?;
            let out = out_dir.join(format!("{}.feat", feats.image));
            write_features(&out, &feats)?;
            Ok((out, feats.len()))
        })
        .collect()
}

const MAGIC: &[u8; 8] = b"ISOPFEAT";
const VERSION: u32 = 1;
const KEYPOINT_BYTES: usize = 24;
const HEADER_BYTES: usize = 8 + 4 + 4 + 4 + 4 + 4 + 4 + 4;
const HASH_BYTES: usize = 32;

/// Serialises features: magic `ISOPFEAT`, version u32, detector u8 + 3 reserved bytes, width,
/// height, descriptor length, keypoint count, name length (u32 each, little endian), the name
/// (UTF-8), keypoints (col, row, size, angle, response as f32; r, g, b, 0), descriptors, and a
/// BLAKE3 hash of everything before it.
pub fn encode_features(f: &Features) -> Vec<u8> {
    let name = f.image.as_bytes();
    let mut b =
        Vec::with_capacity(HEADER_BYTES + name.len() + f.len() * (KEYPOINT_BYTES + f.descriptor_len) + HASH_BYTES);
    b.extend_from_slice(MAGIC);
    b.extend_from_slice(&VERSION.to_le_bytes());
    b.extend_from_slice(&[f.detector.code(), 0, 0, 0]);
    for v in [f.width_px, f.height_px, f.descriptor_len as u32, f.keypoints.len() as u32, name.len() as u32] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    b.extend_from_slice(name);
    for k in &f.keypoints {
        for v in [k.col_px, k.row_px, k.size_px, k.angle_deg, k.response] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&[k.rgb[0], k.rgb[1], k.rgb[2], 0]);
    }
    b.extend_from_slice(&f.descriptors);
    let hash = blake3::hash(&b);
    b.extend_from_slice(hash.as_bytes());
    b
}

/// Parses [`encode_features`] output; any inconsistency is an error naming `file`.
pub fn decode_features(bytes: &[u8], file: &Path) -> Result<Features, FrontendError> {
    let err = |m: String| FrontendError::Artifact { file: file.to_path_buf(), message: m };
    if bytes.len() < HEADER_BYTES + HASH_BYTES || &bytes[..8] != MAGIC {
        return Err(err("missing the ISOPFEAT header".into()));
    }
    let u32_at = |o: usize| u32::from_le_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]]);
    let version = u32_at(8);
    if version != VERSION {
        return Err(err(format!("format version {version}, this program reads version {VERSION}")));
    }
    let detector = Detector::from_code(bytes[12]).ok_or_else(|| err(format!("unknown detector code {}", bytes[12])))?;
    let (width_px, height_px) = (u32_at(16), u32_at(20));
    let (desc_len, n, name_len) = (u32_at(24) as usize, u32_at(28) as usize, u32_at(32) as usize);
    if desc_len != detector.descriptor_len() {
        return Err(err(format!("descriptor length {desc_len} does not fit detector {detector:?}")));
    }
    let expected = n
        .checked_mul(KEYPOINT_BYTES + desc_len)
        .and_then(|v| v.checked_add(HEADER_BYTES + HASH_BYTES))
        .and_then(|v| v.checked_add(name_len));
    if expected != Some(bytes.len()) {
        return Err(err(format!(
            "file is {} bytes, header implies {:?} (truncated or corrupt)",
            bytes.len(),
            expected
        )));
    }
    let body = &bytes[..bytes.len() - HASH_BYTES];
    if blake3::hash(body).as_bytes() != &bytes[bytes.len() - HASH_BYTES..] {
        return Err(err("checksum mismatch (corrupt file)".into()));
    }
    let image = std::str::from_utf8(&bytes[HEADER_BYTES..HEADER_BYTES + name_len])
        .map_err(|_| err("image name is not UTF-8".into()))?
        .to_string();
    let mut o = HEADER_BYTES + name_len;
    let f32_at = |o: usize| f32::from_le_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]]);
    let mut keypoints = Vec::with_capacity(n);
    for i in 0..n {
        let k = Keypoint {
            col_px: f32_at(o),
            row_px: f32_at(o + 4),
            size_px: f32_at(o + 8),
            angle_deg: f32_at(o + 12),
            response: f32_at(o + 16),
            rgb: [bytes[o + 20], bytes[o + 21], bytes[o + 22]],
        };
        if !(k.col_px.is_finite() && k.row_px.is_finite() && k.size_px.is_finite()) {
            return Err(err(format!("keypoint {i} has non-finite coordinates")));
        }
        keypoints.push(k);
        o += KEYPOINT_BYTES;
    }
    let descriptors = bytes[o..o + n * desc_len].to_vec();
    Ok(Features { image, width_px, height_px, detector, descriptor_len: desc_len, keypoints, descriptors })
}

pub fn write_features(path: &Path, f: &Features) -> Result<(), FrontendError> {
    crate::io::write_atomic(path, &encode_features(f)).map_err(|e| FrontendError::io(path, e))
}

pub fn read_features(path: &Path) -> Result<Features, FrontendError> {
    let bytes = std::fs::read(path).map_err(|e| FrontendError::io(path, e))?;
    decode_features(&bytes, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_frame_memory_model_gives_the_measured_peaks() {
        // The brighton frames at 1 thread: 175, 404 and 801 MiB of stage peak (the process's
        // own ~10 MiB included) with working copies of 800, 1600 and 2400 px.
        let mut c = FeatureConfig::default();
        for (dim, peak) in [(800, 175.0), (1600, 404.0), (2400, 801.0)] {
            c.working_max_dim_px = dim;
            let m = c.frame_memory_mb(4000, 2250);
            assert!((m - peak).abs() < 0.08 * peak, "{dim} px: {m:.0} MiB for {peak}");
        }
        // Full resolution: the working copy is the frame.
        c.working_max_dim_px = 0;
        assert!((c.frame_memory_mb(4000, 2250) - 9e6 * 239.0 / 1048576.0).abs() < 1e-6);
    }

    fn sample() -> Features {
        Features {
            image: "DJI_0001.JPG".into(),
            width_px: 4000,
            height_px: 3000,
            detector: Detector::Orb,
            descriptor_len: 32,
            keypoints: (0..5)
                .map(|i| Keypoint {
                    col_px: 10.25 + i as f32,
                    row_px: 2999.75,
                    size_px: 31.0,
                    angle_deg: 12.5,
                    response: 0.001 * i as f32,
                    rgb: [i as u8, 2, 3],
                })
                .collect(),
            descriptors: (0..160).map(|i| (i * 7 % 256) as u8).collect(),
        }
    }

    #[test]
    fn artifact_round_trip_and_garbage_rejection() {
        let f = sample();
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("a.feat");
        write_features(&p, &f).unwrap();
        assert_eq!(read_features(&p).unwrap(), f);
        let bytes = encode_features(&f);
        assert_eq!(bytes.len(), HEADER_BYTES + 12 + 5 * (24 + 32) + 32);
        let file = Path::new("x.feat");
        // Garbage, truncation, a flipped bit, a wrong version: errors, never panics.
        assert!(decode_features(b"", file).is_err());
        assert!(decode_features(b"not a feature file at all, just some text......", file).is_err());
        for cut in [1, 10, HEADER_BYTES, bytes.len() - 1] {
            let e = decode_features(&bytes[..cut], file).unwrap_err().to_string();
            assert!(e.starts_with("x.feat: not a valid feature file"), "{e}");
        }
        let mut flipped = bytes.clone();
        flipped[HEADER_BYTES + 20] ^= 1;
        assert!(decode_features(&flipped, file).unwrap_err().to_string().contains("checksum"));
        let mut v2 = bytes.clone();
        v2[8] = 2;
        assert!(decode_features(&v2, file).unwrap_err().to_string().contains("version 2"));
        let mut huge = bytes.clone();
        huge[28..32].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode_features(&huge, file).is_err());
        // Random bytes after a valid magic.
        let mut rnd = MAGIC.to_vec();
        rnd.extend((0..500u32).map(|i| (i.wrapping_mul(2654435761) >> 13) as u8));
        assert!(decode_features(&rnd, file).is_err());
    }

    #[test]
    fn bucketing_spreads_the_budget_over_cells() {
        // Cell 0 holds 100 strong keypoints, cells 1..3 hold 5 weak ones each.
        let mut resp = vec![];
        let mut cells = vec![];
        for i in 0..100 {
            resp.push(10.0 + i as f32);
            cells.push(0);
        }
        for c in 1..4 {
            for i in 0..5 {
                resp.push(i as f32);
                cells.push(c);
            }
        }
        let keep = bucket(&resp, &cells, 4, 40);
        assert_eq!(keep.len(), 40);
        for c in 1..4 {
            assert_eq!(keep.iter().filter(|&&i| cells[i] == c).count(), 5, "cell {c} fully used");
        }
        // Cell 0 gets its quota of 10 plus the 15 left over; its strongest ones.
        let c0: Vec<usize> = keep.iter().copied().filter(|&i| cells[i] == 0).collect();
        assert_eq!(c0.len(), 25);
        assert!(c0.iter().all(|&i| i >= 75));
        assert_eq!(bucket(&resp[..3], &cells[..3], 4, 40), vec![2, 1, 0]);
    }

    #[test]
    fn config_defaults_and_unknown_fields() {
        let c: FeatureConfig = toml::from_str("detector = \"akaze\"\nmax_keypoints = 100").unwrap();
        assert_eq!(c.detector, Detector::Akaze);
        assert_eq!(c.grid_cols, 8);
        assert!(toml::from_str::<FeatureConfig>("max_keypoint = 5").is_err());
        assert!(FeatureConfig { max_keypoints: 0, ..Default::default() }.validate().is_err());
    }

    #[test]
    fn detect_reports_decode_errors_with_the_file_name() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("broken.jpg");
        std::fs::write(&p, b"\xff\xd8\xff garbage").unwrap();
        let e = detect(&p, &FeatureConfig::default()).unwrap_err().to_string();
        assert!(e.contains("broken.jpg"), "{e}");
    }

    #[test]
    #[cfg_attr(not(feature = "opencv"), ignore = "needs OpenCV")]
    fn detect_on_a_synthetic_png_rescales_to_full_frame() {
        // Blobs at known full-frame positions in a 16-bit grey PNG; detect at half size.
        // (AKAZE misses blobs within ~60 px of the top edge at this scale: keep them inside.)
        let (w, h) = (640u32, 480u32);
        let blobs: Vec<(f64, f64)> =
            (0..24).map(|i| (100.0 + (i % 6) as f64 * 88.3, 160.0 + (i / 6) as f64 * 60.7)).collect();
        let mut img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::new(w, h);
        for (x, y, p) in img.enumerate_pixels_mut() {
            let (u, v) = (x as f64 + 0.5, y as f64 + 0.5);
            let val: f64 =
                blobs.iter().map(|&(c, r)| (-((u - c).powi(2) + (v - r).powi(2)) / (2.0 * 36.0)).exp()).sum();
            *p = image::Luma([(5000.0 + 50000.0 * val.min(1.0)) as u16]);
        }
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("blobs.png");
        img.save(&path).unwrap();
        let cfg = FeatureConfig {
            working_max_dim_px: 320,
            detector: Detector::Akaze,
            akaze_threshold: 0.0001,
            ..Default::default()
        };
        let f = detect(&path, &cfg).unwrap();
        assert_eq!((f.width_px, f.height_px, f.image.as_str()), (640, 480, "blobs.png"));
        let mut hit = 0;
        for &(c, r) in &blobs {
            let near =
                f.keypoints.iter().map(|k| (k.col_px as f64 - c).hypot(k.row_px as f64 - r)).fold(f64::MAX, f64::min);
            if near < 0.1 {
                hit += 1;
            }
        }
        assert!(hit >= 18, "{hit} of 24 blobs found within 0.1 px");
        assert_eq!(f.descriptors.len(), f.len() * 61);
        assert!(f.keypoints.iter().all(|k| k.rgb[0] == k.rgb[1] && k.rgb[1] == k.rgb[2]), "grey source");
    }
}
