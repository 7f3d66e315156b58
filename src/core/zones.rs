//! Site floors and zones (issue 13, items 2 and 3, pure part): which floor a height is on, whether
//! a point lies in a zone's polygon, and a stream's zone entries and exits.
//!
//! A site's coordinates are the tracker's map frame (metres, Z up). A floor is a band of heights
//! `[base_m, base_m + height_m)`; a zone is a simple polygon on one floor (its vertices in order,
//! either winding, not closed: the last vertex joins the first). A position is in a zone when it
//! is on the zone's floor and inside the polygon by the even-odd rule; a point on an edge counts
//! as inside (a subject standing on a doorway line is in the room it is entering).
//!
//! Entry and exit are debounced by [`ZONE_MARGIN_M`]: once inside, a subject has left only when
//! more than that outside the polygon, so a position jittering on the boundary (the estimate's
//! noise is centimetres) does not raise an entry and an exit every sample.

use serde::{Deserialize, Serialize};

/// A zone is left only once the position is this far outside its polygon, metres.
pub const ZONE_MARGIN_M: f64 = 0.25;
/// Vertices of one zone at most (a hand-drawn room outline needs tens).
pub const MAX_VERTICES: usize = 256;

/// A floor of a site: heights `[base_m, base_m + height_m)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Floor {
    pub name: String,
    pub base_m: f64,
    pub height_m: f64,
}

/// A zone: a polygon on one floor (an index into the site's floors).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Zone {
    pub id: i64,
    pub name: String,
    pub floor: usize,
    pub polygon: Vec<[f64; 2]>,
}

/// Why floors or a zone are refused; the message names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct ZoneError {
    pub field: String,
    pub message: String,
}

fn err(field: impl Into<String>, message: impl Into<String>) -> ZoneError {
    ZoneError {
        field: field.into(),
        message: message.into(),
    }
}

/// Floors must be finite, positive in height, and not overlap (each height has one floor).
pub fn validate_floors(floors: &[Floor]) -> Result<(), ZoneError> {
    for (i, f) in floors.iter().enumerate() {
        if !f.base_m.is_finite() {
            return Err(err(format!("floors[{i}].base_m"), "not a finite number"));
        }
        if !(f.height_m.is_finite() && f.height_m > 0.0) {
            return Err(err(
                format!("floors[{i}].height_m"),
                "not a positive number",
            ));
        }
        for (j, g) in floors.iter().enumerate().take(i) {
            if f.base_m < g.base_m + g.height_m && g.base_m < f.base_m + f.height_m {
                return Err(err(
                    format!("floors[{i}]"),
                    format!("overlaps floors[{j}] ({:?})", g.name),
                ));
            }
        }
    }
    Ok(())
}

/// The floor a height is on, if any.
pub fn floor_of(z: f64, floors: &[Floor]) -> Option<usize> {
    floors
        .iter()
        .position(|f| z >= f.base_m && z < f.base_m + f.height_m)
}

fn orient(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> f64 {
    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
}

/// Whether segments `ab` and `cd` cross at a point inside both (touching at a shared end
/// does not count).
fn proper_cross(a: [f64; 2], b: [f64; 2], c: [f64; 2], d: [f64; 2]) -> bool {
    let (d1, d2) = (orient(a, b, c), orient(a, b, d));
    let (d3, d4) = (orient(c, d, a), orient(c, d, b));
    d1 * d2 < 0.0 && d3 * d4 < 0.0
}

/// A zone must have 3 to [`MAX_VERTICES`] finite vertices, a floor the site has, no two edges
/// crossing, and a non-zero area.
pub fn validate_zone(z: &Zone, floors: usize) -> Result<(), ZoneError> {
    let p = &z.polygon;
    if p.len() < 3 || p.len() > MAX_VERTICES {
        return Err(err(
            "polygon",
            format!("needs 3 to {MAX_VERTICES} vertices, has {}", p.len()),
        ));
    }
    if let Some(i) = p
        .iter()
        .position(|v| !(v[0].is_finite() && v[1].is_finite()))
    {
        return Err(err(format!("polygon[{i}]"), "not a finite point"));
    }
    if z.floor >= floors {
        return Err(err(
            "floor",
            format!(
                "the site has {floors} floors (0 to {})",
                floors.saturating_sub(1)
            ),
        ));
    }
    let n = p.len();
    for i in 0..n {
        for j in i + 1..n {
            let (a, b) = (p[i], p[(i + 1) % n]);
            let (c, d) = (p[j], p[(j + 1) % n]);
            if proper_cross(a, b, c, d) {
                return Err(err(
                    "polygon",
                    format!("edges {i} and {j} cross (the outline must not intersect itself)"),
                ));
            }
        }
    }
    let area2: f64 = (0..n)
        .map(|i| {
            let (a, b) = (p[i], p[(i + 1) % n]);
            a[0] * b[1] - b[0] * a[1]
        })
        .sum();
    if area2.abs() < 1e-9 {
        return Err(err("polygon", "has no area"));
    }
    Ok(())
}

/// Distance from `q` to segment `ab`.
fn segment_distance(q: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let s = if len2 > 0.0 {
        (((q[0] - a[0]) * dx + (q[1] - a[1]) * dy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (q[0] - a[0] - s * dx).hypot(q[1] - a[1] - s * dy)
}

/// Distance from `q` to the polygon's outline.
pub fn outline_distance(q: [f64; 2], poly: &[[f64; 2]]) -> f64 {
    let n = poly.len();
    (0..n)
        .map(|i| segment_distance(q, poly[i], poly[(i + 1) % n]))
        .fold(f64::INFINITY, f64::min)
}

/// Whether `q` is inside `poly` (even-odd rule) or on its outline.
pub fn contains(poly: &[[f64; 2]], q: [f64; 2]) -> bool {
    if outline_distance(q, poly) < 1e-9 {
        return true;
    }
    let n = poly.len();
    let mut inside = false;
    for i in 0..n {
        let (a, b) = (poly[i], poly[(i + 1) % n]);
        // The edge straddles the horizontal line through q (half-open, so a vertex on the line
        // counts once), and crosses it to the right of q.
        if (a[1] > q[1]) != (b[1] > q[1]) {
            let x = a[0] + (q[1] - a[1]) / (b[1] - a[1]) * (b[0] - a[0]);
            if x > q[0] {
                inside = !inside;
            }
        }
    }
    inside
}

/// A zone entry or exit of one stream.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum ZoneEvent {
    Entered {
        zone: i64,
        t: f64,
        position: [f64; 3],
    },
    Left {
        zone: i64,
        t: f64,
        position: [f64; 3],
    },
}

/// The zones one stream is in.
#[derive(Clone, Debug, Default)]
pub struct ZoneTracker {
    inside: Vec<i64>,
}

impl ZoneTracker {
    pub fn new() -> ZoneTracker {
        ZoneTracker::default()
    }

    /// Takes the stream as inside `zone` (a resumed stream whose zone alert is still open): it
    /// is left when it is next seen outside.
    pub fn assume_inside(&mut self, zone: i64) {
        if !self.inside.contains(&zone) {
            self.inside.push(zone);
        }
    }

    /// The zones the stream is in now.
    pub fn inside(&self) -> &[i64] {
        &self.inside
    }

    /// Feeds one position; returns the entries and exits it made, in the zones' order.
    pub fn push(
        &mut self,
        t: f64,
        position: [f64; 3],
        floors: &[Floor],
        zones: &[Zone],
    ) -> Vec<ZoneEvent> {
        let floor = floor_of(position[2], floors);
        let q = [position[0], position[1]];
        let mut out = Vec::new();
        for z in zones {
            let was = self.inside.contains(&z.id);
            let on_floor = floor == Some(z.floor);
            let now = if !on_floor {
                false
            } else if was {
                contains(&z.polygon, q) || outline_distance(q, &z.polygon) <= ZONE_MARGIN_M
            } else {
                contains(&z.polygon, q)
            };
            if now && !was {
                self.inside.push(z.id);
                out.push(ZoneEvent::Entered {
                    zone: z.id,
                    t,
                    position,
                });
            } else if was && !now {
                self.inside.retain(|&i| i != z.id);
                out.push(ZoneEvent::Left {
                    zone: z.id,
                    t,
                    position,
                });
            }
        }
        // A zone deleted from the site is left silently.
        self.inside.retain(|i| zones.iter().any(|z| z.id == *i));
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn floors() -> Vec<Floor> {
        vec![
            Floor {
                name: "ground".into(),
                base_m: -1.0,
                height_m: 4.0,
            },
            Floor {
                name: "first".into(),
                base_m: 3.0,
                height_m: 3.5,
            },
        ]
    }

    fn room(id: i64, floor: usize) -> Zone {
        Zone {
            id,
            name: format!("room {id}"),
            floor,
            polygon: vec![[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]],
        }
    }

    #[test]
    fn heights_fall_on_their_floors() {
        let f = floors();
        assert_eq!(floor_of(1.0, &f), Some(0));
        assert_eq!(floor_of(3.0, &f), Some(1));
        assert_eq!(floor_of(2.999, &f), Some(0));
        assert_eq!(floor_of(6.5, &f), None);
        assert!(validate_floors(&f).is_ok());
        let mut bad = f.clone();
        bad[1].base_m = 2.0;
        assert_eq!(validate_floors(&bad).unwrap_err().field, "floors[1]");
        bad[1].height_m = 0.0;
        assert_eq!(
            validate_floors(&bad).unwrap_err().field,
            "floors[1].height_m"
        );
    }

    #[test]
    fn points_in_an_l_shaped_room() {
        // An L: the 4 x 3 room without its top-right 2 x 1.5 corner.
        let l = [
            [0.0, 0.0],
            [4.0, 0.0],
            [4.0, 1.5],
            [2.0, 1.5],
            [2.0, 3.0],
            [0.0, 3.0],
        ];
        assert!(contains(&l, [1.0, 1.0]));
        assert!(contains(&l, [3.0, 1.0]));
        assert!(!contains(&l, [3.0, 2.0]), "the cut-out corner");
        assert!(!contains(&l, [5.0, 1.0]));
        // On an edge and on a vertex: inside.
        assert!(contains(&l, [4.0, 1.0]));
        assert!(contains(&l, [2.0, 1.5]));
        // A ray through a vertex (y = 1.5 passes the vertices (4, 1.5) and (2, 1.5)).
        assert!(contains(&l, [1.0, 1.5]));
        assert!(!contains(&l, [-1.0, 1.5]));
        // The distance to the outline: 0.5 from the right edge.
        assert!((outline_distance([4.5, 1.0], &l) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn zones_are_checked_field_by_field() {
        assert!(validate_zone(&room(1, 1), 2).is_ok());
        assert_eq!(validate_zone(&room(1, 2), 2).unwrap_err().field, "floor");
        let mut z = room(1, 0);
        z.polygon.truncate(2);
        assert_eq!(validate_zone(&z, 2).unwrap_err().field, "polygon");
        let mut z = room(1, 0);
        z.polygon[2] = [f64::NAN, 1.0];
        assert_eq!(validate_zone(&z, 2).unwrap_err().field, "polygon[2]");
        // A bow tie crosses itself.
        let mut z = room(1, 0);
        z.polygon = vec![[0.0, 0.0], [4.0, 3.0], [4.0, 0.0], [0.0, 3.0]];
        let e = validate_zone(&z, 2).unwrap_err();
        assert!(e.message.contains("cross"), "{e}");
        // Collinear points have no area.
        z.polygon = vec![[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]];
        assert!(validate_zone(&z, 2).unwrap_err().message.contains("area"));
    }

    #[test]
    fn a_walk_across_a_room_enters_and_leaves_once_despite_jitter() {
        let f = floors();
        let zones = vec![room(7, 0), room(8, 1)];
        let mut tr = ZoneTracker::new();
        let mut events = Vec::new();
        // Along y = 1.5 from x = -2 to 6 in 1 cm steps, with +-10 cm jitter across x (a sawtooth):
        // it enters room 7 once near x = 0 and leaves once near x = 4 + 0.25; room 8 is upstairs.
        for i in 0..=800 {
            let x = -2.0 + i as f64 * 0.01 + if i % 2 == 0 { 0.1 } else { -0.1 };
            events.extend(tr.push(i as f64, [x, 1.5, 1.0], &f, &zones));
        }
        assert_eq!(events.len(), 2, "{events:?}");
        match (events[0], events[1]) {
            (
                ZoneEvent::Entered {
                    zone: 7,
                    position: a,
                    ..
                },
                ZoneEvent::Left {
                    zone: 7,
                    position: b,
                    ..
                },
            ) => {
                assert!(a[0] > -1e-9 && a[0] < 0.2, "{a:?}");
                assert!(b[0] > 4.25 && b[0] < 4.45, "{b:?}");
            }
            other => panic!("{other:?}"),
        }
        // Going upstairs inside the footprint: out of room 7 (floor 0), into room 8 (floor 1).
        tr.push(900.0, [1.0, 1.0, 1.0], &f, &zones);
        assert_eq!(tr.inside(), &[7]);
        let e = tr.push(901.0, [1.0, 1.0, 4.0], &f, &zones);
        assert!(matches!(e[0], ZoneEvent::Left { zone: 7, .. }));
        assert!(matches!(e[1], ZoneEvent::Entered { zone: 8, .. }));
        assert_eq!(tr.inside(), &[8]);
    }
}
