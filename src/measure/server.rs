//! The local measurement page: an HTTP server bound to 127.0.0.1 only; every request must
//! carry the session's random token (`?token=…`), others get 403.
//!
//! * `GET /` the page (one inline HTML/JS/CSS document, nothing from the network);
//! * `GET /api/items` the points, their frames, predictions, chip origins and measurements;
//! * `GET /api/proposal/<item>` the automatic centre of a chip (computed once per frame, for
//!   all its points, and cached; a background thread computes every frame's in the order the
//!   page visits them, so the page rarely waits);
//! * `GET /chip/<item>` the chip, a PNG of `2·CHIP_HALF_PX` pixels square (grey outside the
//!   frame), its top-left pixel at the `x0, y0` the items give;
//! * `POST /measure` `{point, frame, x_px, y_px}`: validated (known point and frame, inside
//!   the frame) and written to the output CSV before the answer;
//! * `DELETE /measure` `{point, frame}`: removes a measurement (written likewise).
//!
//! Every connection has its own thread and is closed after one answer (`Connection: close`):
//! a browser opens six connections at once for a point's chips and proposals, and a server
//! that parks idle keep-alive connections on a small thread pool can leave a request unread
//! for good (seen with tiny_http 0.12, whose pool does that under a burst of connections: a
//! chip of the first page load never arrived). Requests are parsed by `httparse`. The
//! measurement session is behind one lock, so clicks are written in order.

use std::collections::HashMap;
use std::io::{Read, Write};
use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard};

use anyhow::{Context, Result};
use image::GrayImage;
use serde::Deserialize;
use serde_json::json;
use std::net::{TcpListener, TcpStream};
use std::time::Duration;

use super::centre::{propose_frame, Proposal};
use super::{Project, CHIP_HALF_PX, SEARCH_RADIUS_PX};

const PAGE: &str = include_str!("page.html");
/// Decoded frames kept in memory.
const FRAME_CACHE: usize = 8;
/// Largest request head and body read (bytes).
const MAX_HEAD: usize = 16 << 10;
const MAX_BODY: usize = 1 << 20;
/// A connection that sends nothing for this long is closed.
const IDLE: Duration = Duration::from_secs(30);

/// The request methods the page uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    Get,
    Post,
    Delete,
    Other,
}

/// A new random session token (128 bits, hex).
pub fn new_token() -> String {
    use rand::Rng;
    format!("{:032x}", rand::rng().random::<u128>())
}

/// The server's state, shared by the request threads and the background proposals.
pub struct App {
    camera: crate::geometry::Camera,
    /// Each frame's camera (a rig's frames differ).
    frame_cameras: HashMap<String, crate::geometry::Camera>,
    items: Vec<super::Item>,
    session: Mutex<super::session::Session>,
    token: String,
    /// Recently decoded frames, most recent last.
    frames: Mutex<Vec<(PathBuf, Arc<GrayImage>)>>,
    proposals: Mutex<HashMap<usize, Option<Proposal>>>,
}

/// A lock whose holder panicked still guards consistent data here (every update is one
/// insert or one atomic file write), so it is taken over rather than propagated.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

#[derive(Deserialize)]
struct Measure {
    point: String,
    frame: String,
    x_px: Option<f64>,
    y_px: Option<f64>,
}

type Reply = (u16, &'static str, Vec<u8>);

fn json_reply(status: u16, v: serde_json::Value) -> Reply {
    (status, "application/json", v.to_string().into_bytes())
}

fn error(status: u16, msg: impl std::fmt::Display) -> Reply {
    json_reply(status, json!({ "error": msg.to_string() }))
}

impl App {
    pub fn new(project: Project, token: String) -> Self {
        let Project { camera, frame_cameras, items, session } = project;
        Self {
            camera,
            frame_cameras,
            items,
            session: Mutex::new(session),
            token,
            frames: Mutex::new(Vec::new()),
            proposals: Mutex::new(HashMap::new()),
        }
    }

    fn frame(&self, i: usize) -> Result<Arc<GrayImage>> {
        let path = &self.items[i].path;
        {
            let mut frames = lock(&self.frames);
            if let Some(k) = frames.iter().position(|(p, _)| p == path) {
                let e = frames.remove(k);
                frames.push(e);
                return Ok(Arc::clone(&frames.last().expect("just pushed").1));
            }
        }
        // Decoded outside the lock: other requests go on meanwhile.
        let img = Arc::new(image::open(path).with_context(|| format!("reading frame {}", path.display()))?.to_luma8());
        let mut frames = lock(&self.frames);
        if !frames.iter().any(|(p, _)| p == path) {
            if frames.len() >= FRAME_CACHE {
                frames.remove(0);
            }
            frames.push((path.clone(), Arc::clone(&img)));
        }
        Ok(img)
    }

    fn origin(&self, i: usize) -> (i64, i64) {
        let p = &self.items[i].prediction;
        (p.col_px.floor() as i64 - CHIP_HALF_PX, p.row_px.floor() as i64 - CHIP_HALF_PX)
    }

    fn items_json(&self) -> serde_json::Value {
        let session = lock(&self.session);
        let mut points: Vec<serde_json::Value> = Vec::new();
        let mut order: Vec<&str> = Vec::new();
        let mut by_point: HashMap<&str, Vec<serde_json::Value>> = HashMap::new();
        for (i, it) in self.items.iter().enumerate() {
            let p = &it.prediction;
            if !by_point.contains_key(p.point.as_str()) {
                order.push(&p.point);
            }
            let done = session.get(&p.frame, &p.point).map(|o| [o.col_px, o.row_px]);
            let (x0, y0) = self.origin(i);
            by_point.entry(&p.point).or_default().push(json!({
                "item": i, "frame": p.frame, "pred": [p.col_px, p.row_px], "x0": x0, "y0": y0,
                "size": 2 * CHIP_HALF_PX, "done": done,
            }));
        }
        for name in order {
            let role = self.items.iter().find(|it| it.prediction.point == name).map(|it| it.role.clone());
            points.push(json!({ "name": name, "role": role, "frames": by_point.remove(name) }));
        }
        json!({
            "points": points,
            "width_px": self.camera.width_px,
            "height_px": self.camera.height_px,
            "out": session.path().display().to_string(),
        })
    }

    /// The items of the frame of item `i`.
    fn same_frame(&self, i: usize) -> Vec<usize> {
        let path = &self.items[i].path;
        (0..self.items.len()).filter(|j| self.items[*j].path == *path).collect()
    }

    fn proposal(&self, i: usize) -> Result<Option<Proposal>> {
        if let Some(p) = lock(&self.proposals).get(&i) {
            return Ok(*p);
        }
        self.propose_frame_of(i)?;
        Ok(lock(&self.proposals)[&i])
    }

    /// Computes the proposals of every point of item `i`'s frame at once (they share its DG
    /// shift), outside the lock.
    fn propose_frame_of(&self, i: usize) -> Result<()> {
        let img = self.frame(i)?;
        let same = self.same_frame(i);
        let preds: Vec<(f64, f64)> =
            same.iter().map(|j| (self.items[*j].prediction.col_px, self.items[*j].prediction.row_px)).collect();
        let found = propose_frame(&img, &preds, SEARCH_RADIUS_PX);
        let mut proposals = lock(&self.proposals);
        for (j, prop) in same.iter().zip(found) {
            proposals.entry(*j).or_insert(prop);
        }
        Ok(())
    }

    /// Every frame's proposals, in the order the page shows the points (run in the background;
    /// a frame that cannot be read is left to the request, which reports it).
    pub fn precompute_proposals(&self) {
        let mut order: Vec<&str> = Vec::new();
        for it in &self.items {
            if !order.contains(&it.prediction.point.as_str()) {
                order.push(&it.prediction.point);
            }
        }
        for point in order {
            for i in (0..self.items.len()).filter(|i| self.items[*i].prediction.point == point) {
                if !lock(&self.proposals).contains_key(&i) {
                    let _ = self.propose_frame_of(i);
                }
            }
        }
    }

    fn chip(&self, i: usize) -> Result<Vec<u8>> {
        let img = self.frame(i)?;
        let (x0, y0) = self.origin(i);
        let n = (2 * CHIP_HALF_PX) as u32;
        let chip = GrayImage::from_fn(n, n, |c, r| {
            let (x, y) = (x0 + c as i64, y0 + r as i64);
            if x >= 0 && y >= 0 && x < img.width() as i64 && y < img.height() as i64 {
                *img.get_pixel(x as u32, y as u32)
            } else {
                image::Luma([128])
            }
        });
        let mut png = Vec::new();
        chip.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
        Ok(png)
    }

    fn find(&self, point: &str, frame: &str) -> Option<usize> {
        self.items.iter().position(|it| it.prediction.point == point && it.prediction.frame == frame)
    }

    /// Answers one request: method, URL (path and query) and body.
    pub fn handle(&self, method: &Method, url: &str, body: &[u8]) -> Reply {
        let (path, query) = url.split_once('?').unwrap_or((url, ""));
        let token_ok = query.split('&').any(|kv| kv.strip_prefix("token=") == Some(self.token.as_str()));
        if !token_ok {
            return (403, "text/plain; charset=utf-8", b"403: this page needs the token of its URL\n".to_vec());
        }
        let item = |rest: &str| rest.parse::<usize>().ok().filter(|i| *i < self.items.len());
        match (method, path) {
            (Method::Get, "/") => (200, "text/html; charset=utf-8", PAGE.as_bytes().to_vec()),
            (Method::Get, "/api/items") => json_reply(200, self.items_json()),
            (Method::Get, p) if p.starts_with("/api/proposal/") => match item(&p["/api/proposal/".len()..]) {
                None => error(404, "no such chip"),
                Some(i) => match self.proposal(i) {
                    Ok(Some(pr)) => {
                        json_reply(200, json!({ "x": pr.col_px, "y": pr.row_px, "kind": pr.kind, "score": pr.score }))
                    }
                    Ok(None) => json_reply(200, json!({ "x": null, "y": null })),
                    Err(e) => error(500, format!("{e:#}")),
                },
            },
            (Method::Get, p) if p.starts_with("/chip/") => match item(&p["/chip/".len()..]) {
                None => error(404, "no such chip"),
                Some(i) => match self.chip(i) {
                    Ok(png) => (200, "image/png", png),
                    Err(e) => error(500, format!("{e:#}")),
                },
            },
            (Method::Post, "/measure") | (Method::Delete, "/measure") => {
                let m: Measure = match serde_json::from_slice(body) {
                    Ok(m) => m,
                    Err(e) => return error(400, format!("request body: {e}")),
                };
                let Some(i) = self.find(&m.point, &m.frame) else {
                    return error(400, format!("point `{}` is not offered in frame `{}`", m.point, m.frame));
                };
                let mut session = lock(&self.session);
                let res = if *method == Method::Delete {
                    session.remove(&m.frame, &m.point).map(|_| ())
                } else {
                    let (Some(x), Some(y)) = (m.x_px, m.y_px) else { return error(400, "x_px and y_px are needed") };
                    let cam = self.frame_cameras.get(&m.frame).unwrap_or(&self.camera);
                    if !cam.contains_pixel(x, y) {
                        return error(
                            400,
                            format!(
                                "({x}, {y}) lies outside frame `{}` ({}×{} px)",
                                m.frame, cam.width_px, cam.height_px
                            ),
                        );
                    }
                    session.set(&m.frame, &m.point, x, y, None)
                };
                match res {
                    Ok(()) => {
                        let done = session.get(&m.frame, &m.point).map(|o| [o.col_px, o.row_px]);
                        json_reply(200, json!({ "item": i, "done": done, "measured": session.observations().len() }))
                    }
                    Err(e) => error(500, format!("{e:#}")),
                }
            }
            _ => error(404, "not found"),
        }
    }
}

/// Reads one request (method, target, body); `Err` carries the status to answer with.
fn read_request(stream: &mut TcpStream) -> std::result::Result<(Method, String, Vec<u8>), (u16, &'static str)> {
    let mut buf = Vec::with_capacity(2048);
    let mut chunk = [0u8; 4096];
    loop {
        let n = stream.read(&mut chunk).map_err(|_| (408, "request not received"))?;
        if n == 0 {
            return Err((400, "connection closed before a whole request"));
        }
        buf.extend_from_slice(&chunk[..n]);
        let mut headers = [httparse::EMPTY_HEADER; 64];
        let mut req = httparse::Request::new(&mut headers);
        match req.parse(&buf) {
            Ok(httparse::Status::Complete(head_len)) => {
                let method = match req.method {
                    Some("GET") => Method::Get,
                    Some("POST") => Method::Post,
                    Some("DELETE") => Method::Delete,
                    _ => Method::Other,
                };
                let target = req.path.unwrap_or("/").to_string();
                let length = req
                    .headers
                    .iter()
                    .find(|h| h.name.eq_ignore_ascii_case("content-length"))
                    .map(|h| std::str::from_utf8(h.value).ok().and_then(|v| v.trim().parse::<usize>().ok()))
                    .unwrap_or(Some(0))
                    .ok_or((400, "unreadable Content-Length"))?;
                if length > MAX_BODY {
                    return Err((413, "request body too large"));
                }
                let mut body = buf[head_len..].to_vec();
                while body.len() < length {
                    let n = stream.read(&mut chunk).map_err(|_| (408, "request body not received"))?;
                    if n == 0 {
                        return Err((400, "connection closed inside the request body"));
                    }
                    body.extend_from_slice(&chunk[..n]);
                }
                body.truncate(length);
                return Ok((method, target, body));
            }
            Ok(httparse::Status::Partial) if buf.len() < MAX_HEAD => continue,
            Ok(httparse::Status::Partial) => return Err((431, "request head too large")),
            Err(_) => return Err((400, "not an HTTP request")),
        }
    }
}

fn reason(status: u16) -> &'static str {
    match status {
        200 => "OK",
        400 => "Bad Request",
        403 => "Forbidden",
        404 => "Not Found",
        408 => "Request Timeout",
        413 => "Payload Too Large",
        431 => "Request Header Fields Too Large",
        _ => "Internal Server Error",
    }
}

/// Answers one request on `stream` and closes it.
fn answer(mut stream: TcpStream, app: &App) -> std::io::Result<()> {
    stream.set_read_timeout(Some(IDLE))?;
    stream.set_write_timeout(Some(IDLE))?;
    let (status, ctype, data) = match read_request(&mut stream) {
        Ok((method, target, body)) => app.handle(&method, &target, &body),
        Err((status, msg)) => (status, "text/plain; charset=utf-8", format!("{status}: {msg}\n").into_bytes()),
    };
    let head = format!(
        "HTTP/1.1 {status} {}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nConnection: close\r\n\r\n",
        reason(status),
        data.len()
    );
    stream.write_all(head.as_bytes())?;
    stream.write_all(&data)?;
    stream.flush()?;
    let _ = stream.shutdown(std::net::Shutdown::Write);
    Ok(())
}

/// Serves `project` on 127.0.0.1:`port` (0: any free port) until the process ends. The URL
/// (with the token) goes to stdout as the first line when `print_url`, and to stderr always.
pub fn serve(project: Project, port: u16, print_url: bool) -> Result<()> {
    let listener = TcpListener::bind(("127.0.0.1", port)).with_context(|| format!("listening on 127.0.0.1:{port}"))?;
    let addr = listener.local_addr().context("the server has no address")?;
    let token = new_token();
    let url = format!("http://127.0.0.1:{}/?token={token}", addr.port());
    let (n_items, out) = (project.items.len(), project.session.path().display().to_string());
    let measured = project.session.observations().len();
    if print_url {
        let mut so = std::io::stdout().lock();
        writeln!(so, "{url}")?;
        so.flush()?;
    }
    eprintln!(
        "measuring {n_items} point-frame chips ({measured} measurements in {out} so far); every click is written at once.\nOpen {url}\n(Ctrl-C ends the session.)"
    );
    let app = Arc::new(App::new(project, token));
    let background = Arc::clone(&app);
    std::thread::spawn(move || background.precompute_proposals());
    for stream in listener.incoming() {
        match stream {
            Ok(stream) => {
                let app = Arc::clone(&app);
                std::thread::spawn(move || {
                    if let Err(e) = answer(stream, &app) {
                        eprintln!("warning: answering a request: {e}");
                    }
                });
            }
            Err(e) => {
                eprintln!("warning: accepting a connection: {e}");
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
    Ok(())
}
