//! What vendor files hold, before any synchronisation or calibration: per-device inertial
//! recordings, each on its own clock ([`ImuRecording`]), and optical marker captures
//! ([`MarkerRecording`]). The importers (`xio`, `xsens`, `c3d`, `trc`) produce these; the session
//! builder resamples them onto one grid and turns them into a [`crate::core::session::CaptureSession`].
//!
//! Units are fixed here so that every importer converts once, at the edge: time in seconds,
//! angular rate in rad/s, specific force in m/s^2 (1 g = [`STANDARD_GRAVITY`]), magnetic field as
//! the file gives it with its unit named, marker positions in the file's unit with that unit named.

use std::path::PathBuf;

/// Standard gravity (m/s^2), for files that give acceleration in g.
pub use crate::core::ahrs::STANDARD_GRAVITY;

/// One channel of one device: samples at the device's own timestamps.
#[derive(Clone, Debug, PartialEq)]
pub struct Series<T> {
    /// Seconds on the device's clock, as recorded (not shifted to start at zero), strictly
    /// increasing after import (importers drop exact duplicate rows and refuse time going back).
    pub t: Vec<f64>,
    /// One value per entry of `t`.
    pub v: Vec<T>,
}

impl<T> Series<T> {
    /// An empty series.
    pub fn new() -> Series<T> {
        Series {
            t: Vec::new(),
            v: Vec::new(),
        }
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.t.len()
    }

    /// True when the series holds no samples.
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }
}

impl<T> Default for Series<T> {
    fn default() -> Series<T> {
        Series::new()
    }
}

/// The earth frame a device's orientation output refers to, as its vendor documents it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EarthFrame {
    /// x north, y west, z up (x-io's default; Xsens MTw exports and MTi up to the third
    /// generation).
    Nwu,
    /// x east, y north, z up (Xsens DOT and newer MTi).
    Enu,
    /// x north, y east, z down.
    Ned,
}

/// One inertial unit's recording as its vendor file(s) hold it.
#[derive(Clone, Debug, PartialEq)]
pub struct ImuRecording {
    /// The unit's name as the recording gives it (folder name, `Command.json`, file name), e.g.
    /// `"Left Foot"`, `"Pelvis"`.
    pub name: String,
    /// The unit's serial number or device id, where the recording gives one.
    pub serial: Option<String>,
    /// The files this recording was read from.
    pub sources: Vec<PathBuf>,
    /// Orientation of the sensor frame in the earth frame, unit quaternions `[w, x, y, z]`, where
    /// the file has one (computed by the unit's own filter).
    pub orientation: Option<Series<[f64; 4]>>,
    /// The earth frame of `orientation`.
    pub earth_frame: Option<EarthFrame>,
    /// Angular rate in the sensor frame, rad/s.
    pub gyro: Option<Series<[f64; 3]>>,
    /// Specific force (accelerometer) in the sensor frame, m/s^2.
    pub accel: Option<Series<[f64; 3]>>,
    /// Magnetic field in the sensor frame, in `mag_unit`.
    pub mag: Option<Series<[f64; 3]>>,
    /// The unit of `mag` as the file names it (`"a.u."`, `"G"`, `"uT"`).
    pub mag_unit: Option<String>,
    /// Nominal output rate in Hz, where the file declares one.
    pub rate_hz: Option<f64>,
}

impl ImuRecording {
    /// The gyroscope and accelerometer as one sample sequence for the foot-mounted filter
    /// ([`crate::core::zupt`]): both are read from the same rows, so they share their timestamps;
    /// anything else is refused.
    pub fn inertial_samples(&self) -> Result<Vec<crate::core::zupt::ImuSample>, String> {
        let (Some(g), Some(f)) = (&self.gyro, &self.accel) else {
            return Err("no gyroscope and accelerometer samples (Inertial.csv)".into());
        };
        if g.t != f.t {
            return Err("gyroscope and accelerometer timestamps differ".into());
        }
        Ok(g.t
            .iter()
            .zip(g.v.iter().zip(&f.v))
            .map(|(&t, (w, a))| crate::core::zupt::ImuSample {
                t,
                gyro: nalgebra::Vector3::from(*w),
                accel: nalgebra::Vector3::from(*a),
            })
            .collect())
    }

    /// A recording with a name and nothing else.
    pub fn named(name: impl Into<String>) -> ImuRecording {
        ImuRecording {
            name: name.into(),
            serial: None,
            sources: Vec::new(),
            orientation: None,
            earth_frame: None,
            gyro: None,
            accel: None,
            mag: None,
            mag_unit: None,
            rate_hz: None,
        }
    }
}

/// An optical capture: labelled markers over frames at a fixed rate.
#[derive(Clone, Debug, PartialEq)]
pub struct MarkerRecording {
    /// The file it was read from.
    pub source: PathBuf,
    /// Frames per second.
    pub rate_hz: f64,
    /// Number of the first frame as the file counts it (C3D's first frame, TRC's `Frame#`).
    pub first_frame: u32,
    /// Marker labels, in file order.
    pub labels: Vec<String>,
    /// The positions' unit as the file names it (`"mm"`, `"m"`).
    pub unit: String,
    /// Metres per unit of `unit` (0.001 for `"mm"`).
    pub metres_per_unit: f64,
    /// `frames[f][m]`: marker `m` at frame `f`, in `unit`; `None` where the marker is missing
    /// (occluded, or flagged invalid by the file).
    pub frames: Vec<Vec<Option<[f64; 3]>>>,
}
