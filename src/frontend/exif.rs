//! POS and camera first guesses from image metadata: EXIF GPS and focal length (via
//! `kamadak-exif`) and the attitude tags drone makers write into the XMP packet.
//!
//! # Attitude convention
//!
//! DJI writes `drone-dji:GimbalYawDegree / GimbalPitchDegree / GimbalRollDegree`: the camera
//! gimbal's attitude in the local NED frame as Z-Y-X Euler angles,
//! `R_g^NED = Rz(yaw)·Ry(pitch)·Rx(roll)`, gimbal x = optical axis, y = right, z = down of the
//! picture; pitch 0 looks at the horizon, **pitch −90° looks straight down (nadir)** with the
//! top of the image towards `yaw`. (`FlightYaw/Pitch/RollDegree` are the airframe's NED
//! attitude, which is not the camera's when a gimbal is fitted.) senseFly/Pix4D write
//! `Camera:Yaw / Camera:Pitch / Camera:Roll` with pitch 0 = nadir; we convert them to the DJI
//! form by `pitch − 90°`.
//!
//! The project's POS attitude is `roll,pitch,heading` of a NED body in local ENU
//! (`geometry::rotation_rph`). We define the **nadir camera body**: body x = the direction of the
//! top of the image, y = image right, z = down the optical axis. Its fixed camera-to-body
//! rotation is [`nadir_camera_to_body`] (`R_c^b`: camera x → body y, camera y → body x,
//! camera z → −body z; numerically the matrix `enu_from_ned()`), so a level nadir camera has
//! roll = pitch = 0 and heading = the azimuth of the top of the image. The conversion
//! is exact for any gimbal angles:
//!
//! `R_b^G = T_ENU←NED · Rz(yaw)·Ry(pitch)·Rx(roll) · R_c^g · (R_c^b)ᵀ`, then
//! `(roll, pitch, heading) = geometry::rph_from_rotation(R_b^G)`,
//!
//! with `R_c^g` = camera x → gimbal y, camera y → −gimbal z, camera z → −gimbal x. For gimbal
//! roll 0 it reduces to `roll = 0, pitch = gimbal pitch + 90°, heading = gimbal yaw`. Use the
//! POS records built here with `cam_to_body = nadir_camera_to_body()` (and a zero lever arm:
//! the GNSS antenna offset is not in the metadata).

use std::io::Read;
use std::path::{Path, PathBuf};

use exif::{In, Tag, Value};

use super::FrontendError;
use crate::geometry::{
    enu_from_ned, rot_x, rot_y, rot_z, rotation_rph, rph_from_rotation, Camera, EnuFrame, Mat3, Vec3,
};
use crate::io::pos::{PosFile, PosRecord};

/// Yaw/pitch/roll in degrees as written in the metadata.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct YawPitchRollDeg {
    pub yaw_deg: f64,
    pub pitch_deg: f64,
    pub roll_deg: f64,
}

/// Values read from the XMP packet.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct XmpTags {
    /// Camera (gimbal) attitude in DJI's convention (pitch −90° = nadir); from
    /// `drone-dji:Gimbal*Degree`, or from senseFly `Camera:Yaw/Pitch/Roll` converted.
    pub gimbal: Option<YawPitchRollDeg>,
    /// Where `gimbal` came from: `"drone-dji"` or `"Camera"`.
    pub gimbal_source: Option<&'static str>,
    /// Airframe attitude `drone-dji:Flight*Degree` (NED body Euler angles).
    pub flight: Option<YawPitchRollDeg>,
    pub absolute_altitude_m: Option<f64>,
    pub relative_altitude_m: Option<f64>,
}

/// Metadata of one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameMetadata {
    pub file: PathBuf,
    pub width_px: u32,
    pub height_px: u32,
    pub make: Option<String>,
    pub model: Option<String>,
    pub datetime: Option<String>,
    pub lat_deg: Option<f64>,
    pub lon_deg: Option<f64>,
    /// EXIF GPSAltitude (sign from GPSAltitudeRef), m.
    pub alt_m: Option<f64>,
    pub focal_mm: Option<f64>,
    pub focal_35mm_mm: Option<f64>,
    /// Pixel pitch from EXIF FocalPlaneX/YResolution, when present and plausible (mm).
    pub focal_plane_pixel_mm: Option<f64>,
    pub xmp: XmpTags,
}

/// How many bytes at the start of a file are searched for the XMP packet.
const XMP_SEARCH_BYTES: u64 = 8 << 20;

fn rational_f64(v: &Value, i: usize) -> Option<f64> {
    match v {
        Value::Rational(r) => r.get(i).filter(|r| r.denom != 0).map(|r| r.num as f64 / r.denom as f64),
        Value::SRational(r) => r.get(i).filter(|r| r.denom != 0).map(|r| r.num as f64 / r.denom as f64),
        Value::Short(s) => s.get(i).map(|&x| x as f64),
        Value::Long(s) => s.get(i).map(|&x| x as f64),
        _ => None,
    }
}

fn ascii(v: &Value) -> Option<String> {
    match v {
        Value::Ascii(parts) => {
            let s: String = parts.iter().map(|p| String::from_utf8_lossy(p).into_owned()).collect::<Vec<_>>().join(" ");
            let s = s.trim_matches(|c: char| c == '\0' || c.is_whitespace()).to_string();
            (!s.is_empty()).then_some(s)
        }
        _ => None,
    }
}

fn dms(v: &Value) -> Option<f64> {
    let (d, m, s) = (rational_f64(v, 0)?, rational_f64(v, 1).unwrap_or(0.0), rational_f64(v, 2).unwrap_or(0.0));
    Some(d + m / 60.0 + s / 3600.0)
}

/// Reads EXIF and XMP metadata of one image. Missing tags give `None`; unreadable files and
/// files that are no image give an error naming the file.
pub fn read_metadata(path: &Path) -> Result<FrameMetadata, FrontendError> {
    let (width_px, height_px) = image::image_dimensions(path).map_err(|e| FrontendError::Decode {
        file: path.to_path_buf(),
        message: format!("cannot read image size: {e}"),
    })?;
    let mut meta = FrameMetadata {
        file: path.to_path_buf(),
        width_px,
        height_px,
        make: None,
        model: None,
        datetime: None,
        lat_deg: None,
        lon_deg: None,
        alt_m: None,
        focal_mm: None,
        focal_35mm_mm: None,
        focal_plane_pixel_mm: None,
        xmp: XmpTags::default(),
    };
    let file = std::fs::File::open(path).map_err(|e| FrontendError::io(path, e))?;
    let mut reader = std::io::BufReader::new(file);
    // No EXIF block is not an error: the frame simply has no metadata.
    if let Ok(ex) = exif::Reader::new().read_from_container(&mut reader) {
        let get = |t: Tag| ex.get_field(t, In::PRIMARY).map(|f| &f.value);
        meta.make = get(Tag::Make).and_then(ascii);
        meta.model = get(Tag::Model).and_then(ascii);
        meta.datetime = get(Tag::DateTimeOriginal).or_else(|| get(Tag::DateTime)).and_then(ascii);
        let lat = get(Tag::GPSLatitude).and_then(dms);
        let lon = get(Tag::GPSLongitude).and_then(dms);
        let lat_ref = get(Tag::GPSLatitudeRef).and_then(ascii);
        let lon_ref = get(Tag::GPSLongitudeRef).and_then(ascii);
        meta.lat_deg = lat.map(|v| if lat_ref.as_deref() == Some("S") { -v } else { v });
        meta.lon_deg = lon.map(|v| if lon_ref.as_deref() == Some("W") { -v } else { v });
        let below_sea = matches!(get(Tag::GPSAltitudeRef), Some(Value::Byte(b)) if b.first() == Some(&1));
        meta.alt_m = get(Tag::GPSAltitude).and_then(|v| rational_f64(v, 0)).map(|a| if below_sea { -a } else { a });
        meta.focal_mm = get(Tag::FocalLength).and_then(|v| rational_f64(v, 0)).filter(|f| *f > 0.0);
        meta.focal_35mm_mm = get(Tag::FocalLengthIn35mmFilm).and_then(|v| rational_f64(v, 0)).filter(|f| *f > 0.0);
        let unit_mm = match get(Tag::FocalPlaneResolutionUnit).and_then(|v| rational_f64(v, 0)) {
            Some(3.0) => Some(10.0),
            Some(4.0) => Some(1.0),
            Some(5.0) => Some(1e-3),
            Some(2.0) | None => Some(25.4),
            _ => None,
        };
        let xres = get(Tag::FocalPlaneXResolution).and_then(|v| rational_f64(v, 0)).filter(|r| *r > 0.0);
        // Plausible pixel pitch: 0.5 µm .. 50 µm (many cameras write junk here).
        meta.focal_plane_pixel_mm = xres.zip(unit_mm).map(|(r, u)| u / r).filter(|p| (0.0005..=0.05).contains(p));
    }
    let mut head = Vec::new();
    std::fs::File::open(path)
        .and_then(|f| f.take(XMP_SEARCH_BYTES).read_to_end(&mut head))
        .map_err(|e| FrontendError::io(path, e))?;
    if let Some(packet) = xmp_packet(&head) {
        meta.xmp = parse_xmp(&packet);
        if meta.alt_m.is_none() {
            meta.alt_m = meta.xmp.absolute_altitude_m;
        }
    }
    Ok(meta)
}

/// The XMP packet text (`<x:xmpmeta …>…</x:xmpmeta>`, else `<?xpacket begin …?>…end`) found in
/// raw file bytes; invalid UTF-8 is replaced, never a panic.
pub fn xmp_packet(bytes: &[u8]) -> Option<String> {
    let find = |hay: &[u8], needle: &[u8]| hay.windows(needle.len()).position(|w| w == needle);
    let (start, end) = if let Some(s) = find(bytes, b"<x:xmpmeta") {
        let close = b"</x:xmpmeta>";
        let e = find(&bytes[s..], close).map(|e| s + e + close.len()).unwrap_or(bytes.len());
        (s, e)
    } else {
        let s = find(bytes, b"<?xpacket begin")?;
        let e = find(&bytes[s..], b"<?xpacket end").map(|e| s + e).unwrap_or(bytes.len());
        (s, e)
    };
    Some(String::from_utf8_lossy(&bytes[start..end]).into_owned())
}

/// The text value of an XMP property given by its local name (any namespace prefix), written
/// as an attribute `prefix:Name="v"` / `prefix:Name='v'` or as an element
/// `<prefix:Name>v</prefix:Name>`. The first occurrence with a value wins.
pub fn xmp_value(packet: &str, local_name: &str) -> Option<String> {
    let b = packet.as_bytes();
    let mut from = 0;
    while let Some(off) = packet.get(from..)?.find(local_name) {
        let at = from + off;
        from = at + local_name.len();
        let preceded = at > 0 && b[at - 1] == b':';
        let next = b.get(from).copied();
        let name_ends = !matches!(next, Some(c) if c.is_ascii_alphanumeric() || c == b'_' || c == b'-');
        if !preceded || !name_ends {
            continue;
        }
        // Is this an element name (`<p:Name`) or an attribute?
        let prefix_start = packet[..at - 1]
            .rfind(|c: char| !(c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.'))
            .map(|i| i + 1)
            .unwrap_or(0);
        let is_element = prefix_start > 0 && b[prefix_start - 1] == b'<';
        let rest = &packet[from..];
        if is_element {
            let rest = rest.trim_start();
            let Some(body) = rest.strip_prefix('>') else {
                continue;
            };
            let Some(end) = body.find('<') else { continue };
            let v = body[..end].trim();
            if !v.is_empty() {
                return Some(v.to_string());
            }
        } else {
            let rest = rest.trim_start();
            let Some(rest) = rest.strip_prefix('=') else {
                continue;
            };
            let rest = rest.trim_start();
            let Some(q) = rest.chars().next().filter(|c| *c == '"' || *c == '\'') else {
                continue;
            };
            let Some(end) = rest[1..].find(q) else {
                continue;
            };
            return Some(rest[1..1 + end].trim().to_string());
        }
    }
    None
}

/// A number from an XMP value: decimal with optional sign, or a rational `a/b`.
pub fn parse_xmp_number(s: &str) -> Option<f64> {
    let s = s.trim();
    let v = if let Some((a, b)) = s.split_once('/') {
        let (a, b): (f64, f64) = (a.trim().parse().ok()?, b.trim().parse().ok()?);
        if b == 0.0 {
            return None;
        }
        a / b
    } else {
        s.parse().ok()?
    };
    v.is_finite().then_some(v)
}

fn xmp_number(packet: &str, name: &str) -> Option<f64> {
    xmp_value(packet, name).and_then(|v| parse_xmp_number(&v))
}

fn ypr(packet: &str, yaw: &str, pitch: &str, roll: &str) -> Option<YawPitchRollDeg> {
    Some(YawPitchRollDeg {
        yaw_deg: xmp_number(packet, yaw)?,
        pitch_deg: xmp_number(packet, pitch)?,
        roll_deg: xmp_number(packet, roll).unwrap_or(0.0),
    })
}

/// Parses the attitude and altitude tags of an XMP packet.
pub fn parse_xmp(packet: &str) -> XmpTags {
    let mut t = XmpTags {
        flight: ypr(packet, "FlightYawDegree", "FlightPitchDegree", "FlightRollDegree"),
        absolute_altitude_m: xmp_number(packet, "AbsoluteAltitude"),
        relative_altitude_m: xmp_number(packet, "RelativeAltitude"),
        ..Default::default()
    };
    if let Some(g) = ypr(packet, "GimbalYawDegree", "GimbalPitchDegree", "GimbalRollDegree") {
        t.gimbal = Some(g);
        t.gimbal_source = Some("drone-dji");
    } else if packet.contains("Camera:Yaw") || packet.contains("Camera:Pitch") {
        // senseFly / Pix4D camera namespace: pitch 0 = nadir.
        if let Some(mut g) = ypr(packet, "Yaw", "Pitch", "Roll") {
            g.pitch_deg -= 90.0;
            t.gimbal = Some(g);
            t.gimbal_source = Some("Camera");
        }
    }
    t
}

/// `R_c^b` of the nadir camera body (module docs): camera x → body y (right), camera y →
/// body x (top of image = forward), camera z → −body z (up).
pub fn nadir_camera_to_body() -> Mat3 {
    enu_from_ned()
}

/// Body attitude `(roll, pitch, heading)` in radians (project `roll_pitch_heading`
/// convention, nadir camera body) from DJI gimbal angles in degrees. See the module docs.
pub fn body_rph_from_gimbal(g: &YawPitchRollDeg) -> Vec3 {
    // Camera axes in the gimbal frame (columns): x_c → y_g, y_c → −z_g, z_c → −x_g.
    let cam_to_gimbal = Mat3::new(0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
    let gimbal_to_ned =
        rot_z(g.yaw_deg.to_radians()) * rot_y(g.pitch_deg.to_radians()) * rot_x(g.roll_deg.to_radians());
    let body_to_ground = enu_from_ned() * gimbal_to_ned * cam_to_gimbal * nadir_camera_to_body().transpose();
    rph_from_rotation(&body_to_ground)
}

/// Which attitude the POS records take.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttitudeSource {
    /// The camera gimbal (what the camera pose needs).
    Gimbal,
    /// The airframe (only right for a camera fixed to the airframe, boresight then unknown).
    Flight,
}

/// POS records from metadata: positions converted to local ENU at the first frame with a
/// position (height origin 0, as `io::pos` does for `lat,lon,h`), attitude as `R_b^G` of the
/// nadir camera body ([`body_rph_from_gimbal`]) or the airframe. `image` is the file name.
/// Frames lacking position or attitude are returned by name in the second list (never
/// silently dropped); `None` when no frame has a complete POS.
pub fn pos_from_metadata(metas: &[FrameMetadata], source: AttitudeSource) -> (Option<PosFile>, Vec<String>) {
    let mut records = Vec::new();
    let mut missing = Vec::new();
    let mut frame: Option<EnuFrame> = None;
    for (i, m) in metas.iter().enumerate() {
        let name = m.file.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let att = match source {
            AttitudeSource::Gimbal => m.xmp.gimbal.map(|g| body_rph_from_gimbal(&g)),
            AttitudeSource::Flight => m
                .xmp
                .flight
                .map(|f| Vec3::new(f.roll_deg.to_radians(), f.pitch_deg.to_radians(), f.yaw_deg.to_radians())),
        };
        let (Some(lat), Some(lon), Some(h), Some(rph)) = (m.lat_deg, m.lon_deg, m.alt_m, att) else {
            missing.push(name);
            continue;
        };
        let fr = *frame.get_or_insert(EnuFrame { origin_lat_deg: lat, origin_lon_deg: lon, origin_h_m: 0.0 });
        records.push(PosRecord {
            image: name,
            line: i as u64 + 1,
            position_m: fr.enu_from_geodetic(lat, lon, h),
            body_to_ground: rotation_rph(rph[0], rph[1], rph[2]),
            sigma_position_m: None,
            sigma_attitude_arcsec: None,
        });
    }
    if records.is_empty() {
        return (None, missing);
    }
    (Some(PosFile { records, frame, warnings: Vec::new() }), missing)
}

/// Mean terrain height (m, same height system as the GPS altitude) estimated from DJI's
/// `RelativeAltitude` (height above the take-off point): mean of `alt − relative`.
pub fn terrain_height_from_metadata(metas: &[FrameMetadata]) -> Option<f64> {
    let v: Vec<f64> = metas.iter().filter_map(|m| Some(m.alt_m? - m.xmp.relative_altitude_m?)).collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// Sensor diagonal of the 35 mm format (mm).
const FULL_FRAME_DIAGONAL_MM: f64 = 43.266_615;

/// A first-guess camera (no distortion, principal point at the centre) from metadata. Pixel
/// pitch from EXIF FocalPlaneXResolution when plausible, else from the 35 mm equivalent focal
/// length by the diagonal (the CIPA definition: `ps = 43.27 mm · f / (f35 · diag_px)`), which
/// overestimates the pitch when the frame is a crop of the sensor (16:9 modes). Returns the
/// camera and a note saying where the pitch came from.
pub fn first_guess_camera(m: &FrameMetadata) -> Option<(Camera, String)> {
    let f = m.focal_mm?;
    let (ps, note) = if let Some(ps) = m.focal_plane_pixel_mm {
        (ps, format!("pixel size {:.5} mm from EXIF FocalPlaneXResolution", ps))
    } else {
        let f35 = m.focal_35mm_mm?;
        let diag_px = (m.width_px as f64).hypot(m.height_px as f64);
        let ps = FULL_FRAME_DIAGONAL_MM * f / (f35 * diag_px);
        (ps, format!("pixel size {:.5} mm from the 35 mm equivalent focal length {f35} mm", ps))
    };
    let cam = Camera::pinhole(m.width_px, m.height_px, ps, f);
    Some((cam, note))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::CameraPose;

    #[test]
    fn xmp_values_as_attributes_and_elements() {
        let p = r#"<x:xmpmeta><rdf:Description drone-dji:GimbalYawDegree="+45.00"
            drone-dji:GimbalPitchDegree = '-89.90' drone-dji:GimbalYawDegreeX="7">
            <drone-dji:GimbalRollDegree> 1.5 </drone-dji:GimbalRollDegree>
            <Camera:Yaw>0/100</Camera:Yaw></rdf:Description></x:xmpmeta>"#;
        assert_eq!(xmp_value(p, "GimbalYawDegree").as_deref(), Some("+45.00"));
        assert_eq!(xmp_number(p, "GimbalPitchDegree"), Some(-89.9));
        assert_eq!(xmp_number(p, "GimbalRollDegree"), Some(1.5));
        assert_eq!(xmp_number(p, "Yaw"), Some(0.0));
        assert_eq!(xmp_value(p, "Missing"), None);
        let t = parse_xmp(p);
        assert_eq!(t.gimbal, Some(YawPitchRollDeg { yaw_deg: 45.0, pitch_deg: -89.9, roll_deg: 1.5 }));
        assert_eq!(t.gimbal_source, Some("drone-dji"));
    }

    #[test]
    fn sensefly_pitch_zero_is_nadir() {
        let p = r#"<x:xmpmeta><rdf:Description Camera:Yaw="30" Camera:Pitch="2" Camera:Roll="-1"/></x:xmpmeta>"#;
        let t = parse_xmp(p);
        assert_eq!(t.gimbal_source, Some("Camera"));
        assert_eq!(t.gimbal, Some(YawPitchRollDeg { yaw_deg: 30.0, pitch_deg: -88.0, roll_deg: -1.0 }));
    }

    #[test]
    fn xmp_parsing_never_panics_on_garbage() {
        for p in [
            "",
            ":",
            "GimbalYawDegree",
            ":GimbalYawDegree",
            ":GimbalYawDegree=",
            ":GimbalYawDegree=\"",
            "<:GimbalYawDegree>",
            "<a:GimbalYawDegree>1",
            "é:GimbalYawDegree='ü'",
            "\u{0}:GimbalYawDegree>",
        ] {
            let _ = parse_xmp(p);
            let _ = xmp_value(p, "GimbalYawDegree");
        }
        assert_eq!(
            xmp_packet(b"\xff\xd8 junk <x:xmpmeta a='\xff'> truncated"),
            Some("<x:xmpmeta a='\u{fffd}'> truncated".into())
        );
        assert_eq!(xmp_packet(b"nothing here"), None);
        assert_eq!(parse_xmp_number("1/0"), None);
        assert_eq!(parse_xmp_number("+198.31"), Some(198.31));
    }

    fn pose_of(g: YawPitchRollDeg) -> CameraPose {
        let rph = body_rph_from_gimbal(&g);
        CameraPose::from_pos(
            &Vec3::zeros(),
            &rotation_rph(rph[0], rph[1], rph[2]),
            &Vec3::zeros(),
            &nadir_camera_to_body(),
        )
    }

    #[test]
    fn gimbal_nadir_is_level_body_with_heading_yaw() {
        let rph = body_rph_from_gimbal(&YawPitchRollDeg { yaw_deg: 45.0, pitch_deg: -90.0, roll_deg: 0.0 });
        assert!(rph[0].abs() < 1e-9 && rph[1].abs() < 1e-9 && (rph[2].to_degrees() - 45.0).abs() < 1e-9, "{rph:?}");
        let pose = pose_of(YawPitchRollDeg { yaw_deg: 45.0, pitch_deg: -90.0, roll_deg: 0.0 });
        // Looks straight down; the top of the image (camera +y) points north-east.
        assert!((pose.cam_to_ground * -Vec3::z() - Vec3::new(0.0, 0.0, -1.0)).norm() < 1e-9);
        let top = pose.cam_to_ground * Vec3::y();
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert!((top - Vec3::new(h, h, 0.0)).norm() < 1e-9, "{top:?}");
    }

    #[test]
    fn gimbal_oblique_and_rolled_views() {
        // Pitch −60°, yaw 0: optical axis 30° off nadir towards north.
        let pose = pose_of(YawPitchRollDeg { yaw_deg: 0.0, pitch_deg: -60.0, roll_deg: 0.0 });
        let axis = pose.cam_to_ground * -Vec3::z();
        assert!((axis - Vec3::new(0.0, 0.5, -(0.75f64).sqrt())).norm() < 1e-9, "{axis:?}");
        let rph = body_rph_from_gimbal(&YawPitchRollDeg { yaw_deg: 0.0, pitch_deg: -60.0, roll_deg: 0.0 });
        assert!((rph[1].to_degrees() - 30.0).abs() < 1e-9);
        // Horizon view, roll +10°: image right (camera x) dips below the horizon.
        let pose = pose_of(YawPitchRollDeg { yaw_deg: 90.0, pitch_deg: 0.0, roll_deg: 10.0 });
        let axis = pose.cam_to_ground * -Vec3::z();
        assert!((axis - Vec3::new(1.0, 0.0, 0.0)).norm() < 1e-9, "looks east: {axis:?}");
        let right = pose.cam_to_ground * Vec3::x();
        assert!(right[2] < -0.17 && right[1] < -0.98, "right is south and down: {right:?}");
    }

    #[test]
    fn first_guess_camera_from_35mm_equivalent() {
        let m = FrameMetadata {
            file: "a.jpg".into(),
            width_px: 4000,
            height_px: 3000,
            make: None,
            model: None,
            datetime: None,
            lat_deg: None,
            lon_deg: None,
            alt_m: None,
            focal_mm: Some(3.61),
            focal_35mm_mm: Some(20.0),
            focal_plane_pixel_mm: None,
            xmp: XmpTags::default(),
        };
        let (cam, note) = first_guess_camera(&m).unwrap();
        // diag 5000 px: ps = 43.2666·3.61/(20·5000) = 0.0015619 mm.
        assert!((cam.pixel_size_mm - 0.0015619).abs() < 1e-6, "{}", cam.pixel_size_mm);
        assert!(note.contains("35 mm"));
        assert!(first_guess_camera(&FrameMetadata { focal_mm: None, ..m }).is_none());
    }
}
