//! Site plan images (issue 13, item 3): PNG, JPEG or SVG, checked before they are stored. The
//! check reads the structure a browser needs to draw the image (PNG chunks to `IEND`, JPEG
//! segments to a frame header, the SVG root's size) and takes the size in pixels from it; an
//! image that is truncated, of another type than it claims, too large, or (SVG) able to run
//! script or expand entities is refused with the reason.
//!
//! SVG plans are drawn through `<img>` (which never runs script) and served with a
//! `Content-Security-Policy` forbidding it; refusing script, event handlers, `javascript:` URLs,
//! `foreignObject` and DTDs here keeps a stored plan harmless even when opened directly.

/// Bytes of one plan at most: 10 MiB (a floor plan at 4000 x 3000 px is 1 to 3 MB as PNG).
pub const MAX_PLAN_BYTES: usize = 10 << 20;
/// Pixels along either side at most.
pub const MAX_PLAN_SIDE: u32 = 20_000;

/// The plan image types.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlanType {
    Png,
    Jpeg,
    Svg,
}

impl PlanType {
    pub fn media_type(self) -> &'static str {
        match self {
            PlanType::Png => "image/png",
            PlanType::Jpeg => "image/jpeg",
            PlanType::Svg => "image/svg+xml",
        }
    }

    /// From a `Content-Type` (parameters ignored).
    pub fn from_media_type(s: &str) -> Option<PlanType> {
        match s
            .split(';')
            .next()
            .unwrap_or("")
            .trim()
            .to_ascii_lowercase()
            .as_str()
        {
            "image/png" => Some(PlanType::Png),
            "image/jpeg" | "image/jpg" => Some(PlanType::Jpeg),
            "image/svg+xml" => Some(PlanType::Svg),
            _ => None,
        }
    }
}

/// A checked plan: its type and size in pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlanImage {
    pub kind: PlanType,
    pub width: u32,
    pub height: u32,
}

/// Why a plan is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("plan: {0}")]
pub struct PlanError(pub String);

fn bad<T>(m: impl Into<String>) -> Result<T, PlanError> {
    Err(PlanError(m.into()))
}

fn be32(b: &[u8], at: usize) -> Option<u32> {
    Some(u32::from_be_bytes(b.get(at..at + 4)?.try_into().ok()?))
}

fn be16(b: &[u8], at: usize) -> Option<u16> {
    Some(u16::from_be_bytes(b.get(at..at + 2)?.try_into().ok()?))
}

fn sides(kind: PlanType, width: u32, height: u32) -> Result<PlanImage, PlanError> {
    if width == 0 || height == 0 || width > MAX_PLAN_SIDE || height > MAX_PLAN_SIDE {
        return bad(format!(
            "{width} x {height} pixels: each side must be 1 to {MAX_PLAN_SIDE}"
        ));
    }
    Ok(PlanImage {
        kind,
        width,
        height,
    })
}

const PNG_SIGNATURE: &[u8; 8] = b"\x89PNG\r\n\x1a\n";

fn png(b: &[u8]) -> Result<PlanImage, PlanError> {
    if !b.starts_with(PNG_SIGNATURE) {
        return bad("not a PNG (its signature is missing)");
    }
    let mut at = 8usize;
    let mut size = None;
    loop {
        let (Some(len), Some(kind)) = (be32(b, at), b.get(at + 4..at + 8)) else {
            return bad(format!("truncated at byte {at} (no IEND chunk)"));
        };
        let end = at
            .checked_add(12)
            .and_then(|e| e.checked_add(len as usize))
            .filter(|&e| e <= b.len());
        let Some(end) = end else {
            return bad(format!(
                "chunk {:?} at byte {at} runs past the end of the file",
                String::from_utf8_lossy(kind)
            ));
        };
        if size.is_none() {
            if kind != b"IHDR" || len != 13 {
                return bad("the first chunk is not a 13-byte IHDR");
            }
            size = Some((be32(b, at + 8).unwrap_or(0), be32(b, at + 12).unwrap_or(0)));
        }
        if kind == b"IEND" {
            let (w, h) = size.unwrap_or((0, 0));
            return sides(PlanType::Png, w, h);
        }
        at = end;
    }
}

fn jpeg(b: &[u8]) -> Result<PlanImage, PlanError> {
    if !b.starts_with(&[0xFF, 0xD8, 0xFF]) {
        return bad("not a JPEG (no start-of-image marker)");
    }
    if !b.ends_with(&[0xFF, 0xD9]) {
        return bad("truncated (no end-of-image marker)");
    }
    let mut at = 2usize;
    loop {
        let Some(&[ff, marker]) = b.get(at..at + 2) else {
            return bad(format!("truncated at byte {at} (no frame header)"));
        };
        if ff != 0xFF {
            return bad(format!("byte {at}: expected a marker"));
        }
        if marker == 0xFF {
            at += 1; // fill byte
            continue;
        }
        let Some(len) = be16(b, at + 2) else {
            return bad(format!("truncated at byte {at}"));
        };
        // Start-of-frame markers carry the size: C0 to CF except DHT (C4), JPG (C8), DAC (CC).
        if (0xC0..=0xCF).contains(&marker) && ![0xC4, 0xC8, 0xCC].contains(&marker) {
            let (Some(h), Some(w)) = (be16(b, at + 5), be16(b, at + 7)) else {
                return bad("truncated frame header");
            };
            return sides(PlanType::Jpeg, w as u32, h as u32);
        }
        if len < 2 {
            return bad(format!("byte {at}: a segment of length {len}"));
        }
        at += 2 + len as usize;
    }
}

/// An attribute's value in an element's opening tag (`name="v"` or `name='v'`).
fn attribute<'a>(tag: &'a str, name: &str) -> Option<&'a str> {
    let mut rest = tag;
    while let Some(i) = rest.find(name) {
        let before = rest[..i].chars().next_back();
        let after = rest[i + name.len()..].trim_start();
        rest = &rest[i + name.len()..];
        if !before.is_some_and(char::is_whitespace) {
            continue;
        }
        let Some(v) = after.strip_prefix('=') else {
            continue;
        };
        let v = v.trim_start();
        let q = v.chars().next()?;
        if q != '"' && q != '\'' {
            return None;
        }
        let v = &v[1..];
        return v.find(q).map(|e| &v[..e]);
    }
    None
}

/// A length in pixels (`100`, `100px`, `100.5`); other units are refused.
fn pixels(s: &str) -> Option<f64> {
    let s = s.trim();
    let n = s.strip_suffix("px").unwrap_or(s);
    n.parse::<f64>().ok().filter(|v| v.is_finite() && *v > 0.0)
}

fn svg(b: &[u8]) -> Result<PlanImage, PlanError> {
    let Ok(text) = std::str::from_utf8(b) else {
        return bad("an SVG must be UTF-8 text");
    };
    let lower = text.to_ascii_lowercase();
    for (needle, what) in [
        ("<!doctype", "a DTD (entities could expand without bound)"),
        ("<!entity", "an entity declaration"),
        ("<script", "a script element"),
        ("javascript:", "a javascript: URL"),
        ("<foreignobject", "a foreignObject element"),
    ] {
        if lower.contains(needle) {
            return bad(format!("SVG with {what} is not accepted"));
        }
    }
    // Event handler attributes: ` onload=`, ` onclick =` ...
    let bytes = lower.as_bytes();
    for (i, w) in bytes.windows(3).enumerate() {
        if w[0].is_ascii_whitespace() && &w[1..] == b"on" {
            let name: String = lower[i + 1..]
                .chars()
                .take_while(|c| c.is_ascii_alphabetic())
                .collect();
            let after = lower[i + 1 + name.len()..].trim_start();
            if name.len() > 2 && after.starts_with('=') {
                return bad(format!(
                    "SVG with an event handler ({name}) is not accepted"
                ));
            }
        }
    }
    let Some(start) = lower.find("<svg") else {
        return bad("no <svg> root element");
    };
    let Some(len) = text[start..].find('>') else {
        return bad("the <svg> tag is not closed");
    };
    if !lower.contains("</svg>") && !text[start..start + len].ends_with('/') {
        return bad("truncated (no </svg>)");
    }
    let tag = &text[start..start + len];
    let from_box = attribute(tag, "viewBox").and_then(|v| {
        let n: Vec<f64> = v
            .split(|c: char| c.is_whitespace() || c == ',')
            .filter(|p| !p.is_empty())
            .filter_map(|p| p.parse().ok())
            .collect();
        (n.len() == 4 && n[2] > 0.0 && n[3] > 0.0).then(|| (n[2], n[3]))
    });
    let from_attrs = attribute(tag, "width")
        .and_then(pixels)
        .zip(attribute(tag, "height").and_then(pixels));
    // Width and height give the pixels the plan's scale refers to; else the viewBox's units.
    let Some((w, h)) = from_attrs.or(from_box) else {
        return bad("the <svg> root needs width and height in pixels, or a viewBox");
    };
    sides(PlanType::Svg, w.round() as u32, h.round() as u32)
}

/// Checks a plan of the declared type.
pub fn check(kind: PlanType, bytes: &[u8]) -> Result<PlanImage, PlanError> {
    if bytes.len() > MAX_PLAN_BYTES {
        return bad(format!("{} bytes: at most {MAX_PLAN_BYTES}", bytes.len()));
    }
    if bytes.is_empty() {
        return bad("empty");
    }
    match kind {
        PlanType::Png => png(bytes),
        PlanType::Jpeg => jpeg(bytes),
        PlanType::Svg => svg(bytes),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A minimal PNG: signature, IHDR of `w` x `h`, IEND (CRCs are not checked).
    pub fn tiny_png(w: u32, h: u32) -> Vec<u8> {
        let mut b = PNG_SIGNATURE.to_vec();
        b.extend(13u32.to_be_bytes());
        b.extend(b"IHDR");
        b.extend(w.to_be_bytes());
        b.extend(h.to_be_bytes());
        b.extend([8, 2, 0, 0, 0]);
        b.extend([0; 4]);
        b.extend(0u32.to_be_bytes());
        b.extend(b"IEND");
        b.extend([0; 4]);
        b
    }

    #[test]
    fn png_size_and_truncation() {
        let p = tiny_png(640, 480);
        assert_eq!(
            check(PlanType::Png, &p),
            Ok(PlanImage {
                kind: PlanType::Png,
                width: 640,
                height: 480
            })
        );
        let e = check(PlanType::Png, &p[..p.len() - 12]).unwrap_err();
        assert!(e.0.contains("no IEND"), "{e}");
        let e = check(PlanType::Png, &tiny_png(0, 10)).unwrap_err();
        assert!(e.0.contains("0 x 10"), "{e}");
        // A JPEG's bytes declared as PNG.
        let e = check(PlanType::Png, &[0xFF, 0xD8, 0xFF, 0xD9]).unwrap_err();
        assert!(e.0.contains("not a PNG"), "{e}");
    }

    #[test]
    fn jpeg_size_from_the_frame_header() {
        // SOI, an APP0 segment of 16 bytes, SOF0 (length 17, precision 8, height 300, width
        // 400), EOI.
        let mut b = vec![0xFF, 0xD8, 0xFF, 0xE0, 0x00, 0x10];
        b.extend([0; 14]);
        b.extend([0xFF, 0xC0, 0x00, 0x11, 0x08, 0x01, 0x2C, 0x01, 0x90]);
        b.extend([0; 10]);
        b.extend([0xFF, 0xD9]);
        let p = check(PlanType::Jpeg, &b).unwrap();
        assert_eq!((p.width, p.height), (400, 300));
        let e = check(PlanType::Jpeg, &b[..b.len() - 2]).unwrap_err();
        assert!(e.0.contains("end-of-image"), "{e}");
    }

    #[test]
    fn svg_size_and_what_is_refused() {
        let ok = r#"<?xml version="1.0"?><svg xmlns="http://www.w3.org/2000/svg" width="800px" height="600"><rect width="10" height="10"/></svg>"#;
        let p = check(PlanType::Svg, ok.as_bytes()).unwrap();
        assert_eq!((p.width, p.height), (800, 600));
        let boxed = r#"<svg viewBox="0 0 1200 900" xmlns="http://www.w3.org/2000/svg"></svg>"#;
        let p = check(PlanType::Svg, boxed.as_bytes()).unwrap();
        assert_eq!((p.width, p.height), (1200, 900));
        for (bad_svg, why) in [
            (
                r#"<svg width="10" height="10"><script>alert(1)</script></svg>"#,
                "script",
            ),
            (
                r#"<svg width="10" height="10" onload="x()"></svg>"#,
                "onload",
            ),
            (
                r#"<!DOCTYPE svg [<!ENTITY a "aaaa">]><svg width="1" height="1"></svg>"#,
                "DTD",
            ),
            (
                r#"<svg width="10" height="10"><a href="javascript:x()"/></svg>"#,
                "javascript",
            ),
            (r#"<svg width="10" height="10">"#, "truncated"),
            (
                r#"<svg width="10em" height="10em"></svg>"#,
                "width and height",
            ),
            ("<html></html>", "no <svg>"),
        ] {
            let e = check(PlanType::Svg, bad_svg.as_bytes()).unwrap_err();
            assert!(e.0.contains(why), "{bad_svg}: {e}");
        }
    }

    #[test]
    fn oversize_and_empty_are_refused() {
        assert!(check(PlanType::Png, &[]).unwrap_err().0.contains("empty"));
        let big = vec![0u8; MAX_PLAN_BYTES + 1];
        assert!(
            check(PlanType::Png, &big)
                .unwrap_err()
                .0
                .contains("at most")
        );
        assert_eq!(
            PlanType::from_media_type("image/PNG; q=1"),
            Some(PlanType::Png)
        );
        assert_eq!(PlanType::from_media_type("image/gif"), None);
    }
}
