//! Safety alerts of one stream from its estimates and posture (issue 13, item 2): motionless
//! (pre-alert and alarm, as a PASS device), fall, lying too long, and novel motion too long.
//! Pure: the service feeds every sample and persists what comes out; "stream lost" and zones
//! need the service's clock and the site's plan, so they live there.
//!
//! **Motionless** follows NFPA 1982's PASS device: a pre-alert after 30 s without motion and the
//! full alarm 10 s later (40 s), both configurable. "Motion" is a translation of more than
//! [`AlertConfig::motion_m`] (0.15 m: the tracker's estimate of a standing person creeps by
//! millimetres a second, a step moves it 0.5 m or more) or a segment turning by more than
//! [`AlertConfig::motion_deg`] (10 degrees: a shifted leg, a roll onto the side; sensor noise is
//! 0.5 degrees) from where they were when motion last happened. Either clears both alerts.
//!
//! **Fall**: the posture becomes lying within [`AlertConfig::fall_window_s`] (2 s) of having been
//! upright (standing, walking or running). A deliberate lying down through crouching or
//! kneeling takes longer and does not count. Cleared once the subject is upright again.
//!
//! **Lying**: lying held for [`AlertConfig::lying_s`] (60 s), cleared when no longer lying.
//!
//! **Novel**: the tracker flagged every estimate `novel` (a posture change unlike any trained
//! on, so the position is less trustworthy than its sigma says) for [`AlertConfig::novel_s`]
//! (10 s); cleared at the first estimate that is not.

use super::posture::{Angles, Posture, PostureState};
use serde::{Deserialize, Serialize};

/// The thresholds, all configurable per service.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AlertConfig {
    pub motionless_pre_s: f64,
    pub motionless_alarm_s: f64,
    pub motion_m: f64,
    pub motion_deg: f64,
    pub fall_window_s: f64,
    pub lying_s: f64,
    pub novel_s: f64,
}

impl Default for AlertConfig {
    fn default() -> Self {
        AlertConfig {
            motionless_pre_s: 30.0,
            motionless_alarm_s: 40.0,
            motion_m: 0.15,
            motion_deg: 10.0,
            fall_window_s: 2.0,
            lying_s: 60.0,
            novel_s: 10.0,
        }
    }
}

impl AlertConfig {
    /// Every threshold finite and positive, the alarm after the pre-alert.
    pub fn validate(&self) -> Result<(), String> {
        let all = [
            ("motionless_pre_s", self.motionless_pre_s),
            ("motionless_alarm_s", self.motionless_alarm_s),
            ("motion_m", self.motion_m),
            ("motion_deg", self.motion_deg),
            ("fall_window_s", self.fall_window_s),
            ("lying_s", self.lying_s),
            ("novel_s", self.novel_s),
        ];
        for (name, v) in all {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name}: {v} is not a positive number"));
            }
        }
        if self.motionless_alarm_s < self.motionless_pre_s {
            return Err("motionless_alarm_s: must not come before motionless_pre_s".into());
        }
        Ok(())
    }
}

/// The kinds of alert this module raises.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AlertKind {
    MotionlessPre,
    MotionlessAlarm,
    Fall,
    Lying,
    Novel,
}

impl AlertKind {
    pub const ALL: [AlertKind; 5] = [
        AlertKind::MotionlessPre,
        AlertKind::MotionlessAlarm,
        AlertKind::Fall,
        AlertKind::Lying,
        AlertKind::Novel,
    ];

    pub fn name(self) -> &'static str {
        match self {
            AlertKind::MotionlessPre => "motionless_pre",
            AlertKind::MotionlessAlarm => "motionless_alarm",
            AlertKind::Fall => "fall",
            AlertKind::Lying => "lying",
            AlertKind::Novel => "novel",
        }
    }
}

/// What one sample changed.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum AlertEvent {
    /// Raised at stream time `t` (the moment its condition was met) at `position`.
    Raised {
        kind: AlertKind,
        t: f64,
        position: [f64; 3],
    },
    /// Cleared at stream time `t`.
    Cleared { kind: AlertKind, t: f64 },
}

/// One stream's alert state.
#[derive(Clone, Debug)]
pub struct AlertDetector {
    cfg: AlertConfig,
    /// When motion last happened, and the position and segment angles then.
    anchor: Option<(f64, [f64; 3], Angles)>,
    /// Active alerts, by [`AlertKind::ALL`] index.
    active: [bool; 5],
    /// The last time the posture was upright.
    upright_at: Option<f64>,
    /// Since when every estimate was novel.
    novel_since: Option<f64>,
}

fn index(k: AlertKind) -> usize {
    AlertKind::ALL
        .iter()
        .position(|&x| x == k)
        .expect("every kind is in ALL")
}

/// The largest change of a segment angle between two samples, degrees.
fn angle_change(a: &Angles, b: &Angles) -> f64 {
    let pairs = [
        (a.trunk_tilt, b.trunk_tilt),
        (a.thigh[0], b.thigh[0]),
        (a.thigh[1], b.thigh[1]),
        (a.shin[0], b.shin[0]),
        (a.shin[1], b.shin[1]),
        (a.thigh_pitch[0], b.thigh_pitch[0]),
        (a.thigh_pitch[1], b.thigh_pitch[1]),
        // The front axis's elevation, as an angle (a roll onto the side changes it).
        (
            a.facing_z.clamp(-1.0, 1.0).asin().to_degrees(),
            b.facing_z.clamp(-1.0, 1.0).asin().to_degrees(),
        ),
    ];
    pairs.iter().map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

impl AlertDetector {
    /// A detector with `cfg` (checked by [`AlertConfig::validate`] first).
    pub fn new(cfg: AlertConfig) -> AlertDetector {
        AlertDetector {
            cfg,
            anchor: None,
            active: [false; 5],
            upright_at: None,
            novel_since: None,
        }
    }

    /// Takes `k` as active without raising it (a resumed stream whose alert is still open in
    /// storage): it is cleared when its condition ends, as if this detector had raised it.
    pub fn assume_active(&mut self, k: AlertKind) {
        self.active[index(k)] = true;
    }

    /// The alerts active now.
    pub fn active(&self) -> impl Iterator<Item = AlertKind> + '_ {
        AlertKind::ALL
            .into_iter()
            .filter(|&k| self.active[index(k)])
    }

    fn set(
        &mut self,
        k: AlertKind,
        on: bool,
        t: f64,
        position: [f64; 3],
        out: &mut Vec<AlertEvent>,
    ) {
        let i = index(k);
        if self.active[i] == on {
            return;
        }
        self.active[i] = on;
        out.push(if on {
            AlertEvent::Raised {
                kind: k,
                t,
                position,
            }
        } else {
            AlertEvent::Cleared { kind: k, t }
        });
    }

    /// Feeds one sample: stream time `t` (increasing), the estimated position, the segment
    /// angles and posture state of [`super::posture`], and whether the estimate was novel.
    /// Returns what changed, raised alerts with the time their condition was met.
    pub fn push(
        &mut self,
        t: f64,
        position: [f64; 3],
        angles: &Angles,
        posture: &PostureState,
        novel: bool,
    ) -> Vec<AlertEvent> {
        let mut out = Vec::new();
        let c = self.cfg;
        // Motionless.
        let moved = match &self.anchor {
            None => true,
            Some((_, p, a)) => {
                let d = ((position[0] - p[0]).powi(2)
                    + (position[1] - p[1]).powi(2)
                    + (position[2] - p[2]).powi(2))
                .sqrt();
                d > c.motion_m || angle_change(a, angles) > c.motion_deg
            }
        };
        if moved {
            self.anchor = Some((t, position, *angles));
            self.set(AlertKind::MotionlessAlarm, false, t, position, &mut out);
            self.set(AlertKind::MotionlessPre, false, t, position, &mut out);
        } else if let Some((t0, ..)) = self.anchor {
            let still = t - t0;
            if still >= c.motionless_pre_s {
                self.set(
                    AlertKind::MotionlessPre,
                    true,
                    t0 + c.motionless_pre_s,
                    position,
                    &mut out,
                );
            }
            if still >= c.motionless_alarm_s {
                self.set(
                    AlertKind::MotionlessAlarm,
                    true,
                    t0 + c.motionless_alarm_s,
                    position,
                    &mut out,
                );
            }
        }
        // Fall and lying.
        let upright = matches!(
            posture.posture,
            Posture::Standing | Posture::Walking | Posture::Running
        );
        if upright {
            self.upright_at = Some(t);
            self.set(AlertKind::Fall, false, t, position, &mut out);
        }
        if posture.posture.is_lying() {
            // The lying state holds since `since`; a fall if upright shortly before that.
            if let Some(u) = self.upright_at
                && posture.since - u <= c.fall_window_s
            {
                self.set(AlertKind::Fall, true, t, position, &mut out);
            }
            if t - posture.since >= c.lying_s {
                self.set(
                    AlertKind::Lying,
                    true,
                    posture.since + c.lying_s,
                    position,
                    &mut out,
                );
            }
        } else {
            self.set(AlertKind::Lying, false, t, position, &mut out);
        }
        // Novel.
        if novel {
            let since = *self.novel_since.get_or_insert(t);
            if t - since >= c.novel_s {
                self.set(
                    AlertKind::Novel,
                    true,
                    since + c.novel_s,
                    position,
                    &mut out,
                );
            }
        } else {
            self.novel_since = None;
            self.set(AlertKind::Novel, false, t, position, &mut out);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn angles(tilt: f64, thigh: f64) -> Angles {
        Angles {
            trunk_tilt: tilt,
            facing_z: 0.0,
            thigh: [thigh, thigh],
            shin: [0.0, 0.0],
            thigh_pitch: [thigh, thigh],
        }
    }

    fn state(p: Posture, since: f64) -> PostureState {
        PostureState {
            posture: p,
            confidence: 1.0,
            since,
        }
    }

    /// Standing perfectly still from t = 0 at 10 Hz: the pre-alert at exactly 30 s, the alarm
    /// at 40 s, both cleared by the first step.
    #[test]
    fn motionless_pre_alert_and_alarm_then_cleared_by_motion() {
        let mut d = AlertDetector::new(AlertConfig::default());
        let a = angles(0.0, 0.0);
        let st = state(Posture::Standing, 0.0);
        let mut events = Vec::new();
        for i in 0..=450 {
            let t = i as f64 / 10.0;
            // Creeping by 1 mm a second (the tracker's drift) is no motion.
            let p = [0.001 * t, 0.0, 1.0];
            for e in d.push(t, p, &a, &st, false) {
                events.push((t, e));
            }
        }
        assert_eq!(events.len(), 2, "{events:?}");
        assert!(matches!(
            events[0].1,
            AlertEvent::Raised { kind: AlertKind::MotionlessPre, t, .. } if (t - 30.0).abs() < 1e-9
        ));
        assert!(matches!(
            events[1].1,
            AlertEvent::Raised { kind: AlertKind::MotionlessAlarm, t, .. } if (t - 40.0).abs() < 1e-9
        ));
        // A step of 0.5 m clears both.
        let e = d.push(45.1, [0.5, 0.0, 1.0], &a, &st, false);
        assert_eq!(
            e,
            vec![
                AlertEvent::Cleared {
                    kind: AlertKind::MotionlessAlarm,
                    t: 45.1
                },
                AlertEvent::Cleared {
                    kind: AlertKind::MotionlessPre,
                    t: 45.1
                },
            ]
        );
        assert_eq!(d.active().count(), 0);
        // So does a leg moved by more than 10 degrees without any translation, after a new
        // still spell.
        for i in 0..=310 {
            d.push(45.1 + i as f64 / 10.0, [0.5, 0.0, 1.0], &a, &st, false);
        }
        assert_eq!(
            d.active().collect::<Vec<_>>(),
            vec![AlertKind::MotionlessPre]
        );
        let e = d.push(76.3, [0.5, 0.0, 1.0], &angles(0.0, 12.0), &st, false);
        assert_eq!(
            e,
            vec![AlertEvent::Cleared {
                kind: AlertKind::MotionlessPre,
                t: 76.3
            }]
        );
    }

    #[test]
    fn a_quick_drop_to_lying_is_a_fall_a_slow_one_is_not() {
        let c = AlertConfig::default();
        let a = angles(0.0, 0.0);
        let lying = angles(90.0, 90.0);
        // Walking until 10 s, lying (held) from 10.5 s on: a fall, raised when lying holds.
        let mut d = AlertDetector::new(c);
        d.push(10.0, [0.0; 3], &a, &state(Posture::Walking, 0.0), false);
        let e = d.push(
            10.8,
            [0.0; 3],
            &lying,
            &state(Posture::LyingSupine, 10.5),
            false,
        );
        assert!(e.contains(&AlertEvent::Raised {
            kind: AlertKind::Fall,
            t: 10.8,
            position: [0.0; 3]
        }));
        // Up again: cleared.
        let e = d.push(20.0, [0.0; 3], &a, &state(Posture::Standing, 19.7), false);
        assert!(e.contains(&AlertEvent::Cleared {
            kind: AlertKind::Fall,
            t: 20.0
        }));
        // Standing until 10 s, crouching from 10 to 14 s, lying from 14 s: not a fall.
        let mut d = AlertDetector::new(c);
        d.push(10.0, [0.0; 3], &a, &state(Posture::Standing, 0.0), false);
        d.push(
            12.0,
            [0.0; 3],
            &angles(0.0, 90.0),
            &state(Posture::Crouching, 10.0),
            false,
        );
        let e = d.push(
            14.5,
            [0.0; 3],
            &lying,
            &state(Posture::LyingSide, 14.0),
            false,
        );
        assert!(e.iter().all(|e| !matches!(
            e,
            AlertEvent::Raised {
                kind: AlertKind::Fall,
                ..
            }
        )));
    }

    #[test]
    fn lying_too_long_and_novel_too_long() {
        let c = AlertConfig::default();
        let mut d = AlertDetector::new(c);
        let lying = angles(90.0, 90.0);
        let mut raised = Vec::new();
        for i in 0..=700 {
            let t = i as f64 / 10.0;
            // Novel for the first 12 s, then not.
            for e in d.push(
                t,
                [0.0; 3],
                &lying,
                &state(Posture::LyingProne, 0.0),
                t < 12.0,
            ) {
                raised.push(e);
            }
        }
        let at = |k: AlertKind| {
            raised.iter().find_map(|e| match e {
                AlertEvent::Raised { kind, t, .. } if *kind == k => Some(*t),
                _ => None,
            })
        };
        assert_eq!(at(AlertKind::Novel), Some(10.0));
        assert_eq!(at(AlertKind::Lying), Some(60.0));
        assert!(raised.contains(&AlertEvent::Cleared {
            kind: AlertKind::Novel,
            t: 12.0
        }));
        // Never upright: no fall.
        assert_eq!(at(AlertKind::Fall), None);
    }

    /// A resumed stream's open alert, assumed active, is cleared by the first sample that ends
    /// its condition and never raised again.
    #[test]
    fn an_assumed_alert_is_cleared_not_raised() {
        let mut d = AlertDetector::new(AlertConfig::default());
        d.assume_active(AlertKind::MotionlessAlarm);
        d.assume_active(AlertKind::Fall);
        let a = angles(0.0, 0.0);
        let ev = d.push(5.0, [0.0; 3], &a, &state(Posture::Standing, 0.0), false);
        assert!(ev.contains(&AlertEvent::Cleared {
            kind: AlertKind::MotionlessAlarm,
            t: 5.0
        }));
        assert!(ev.contains(&AlertEvent::Cleared {
            kind: AlertKind::Fall,
            t: 5.0
        }));
        assert!(
            ev.iter().all(|e| matches!(e, AlertEvent::Cleared { .. })),
            "{ev:?}"
        );
        assert_eq!(d.active().count(), 0);
    }

    #[test]
    fn bad_configurations_name_the_field() {
        let c = AlertConfig {
            motion_m: f64::NAN,
            ..AlertConfig::default()
        };
        assert!(c.validate().unwrap_err().starts_with("motion_m"));
        let c = AlertConfig {
            motionless_alarm_s: 20.0,
            ..AlertConfig::default()
        };
        assert!(c.validate().unwrap_err().starts_with("motionless_alarm_s"));
        assert!(AlertConfig::default().validate().is_ok());
    }
}
