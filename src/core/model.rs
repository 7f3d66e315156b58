//! Training a translation manifold (paper, section 3.2.1) and the fitted model.
//!
//! From synchronised sessions: successive differences of posture and position; translations
//! rotated by minus the heading at the start of each interval into the body frame and divided by
//! `dt` (equations 6-8); PCA of the posture differences to `d` dimensions (9-10); projection without
//! centring (11); k-means with k-means++ seeding and seeded restarts (12); one least-squares map per
//! cluster and axis (13-16), solved by SVD. The defaults are the paper's; every option beyond it
//! (centring, intercept, ridge, the kinematic encoding) is off by default.
//!
//! [`TrainParams`] are checked before any data is touched ([`ParamError`]); problems with the data
//! are [`FitError`]s. The fitted [`TranslationModel`] is a versioned serde value.

use super::features::{FeatureEncoding, FeatureError, FeatureSpec};
use super::kmeans::{KMeansAlgorithm, KMeansError, KMeansParams, kmeans_with_progress};
use super::lstsq;
use super::math::rotate_z;
use super::pca::{Pca, PcaError};
use super::session::{CaptureSession, SessionError};
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

/// Version of the model's serialised form written by this build.
pub const MODEL_FORMAT_VERSION: u32 = 1;

/// How many clusters to fit.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClusterCount {
    /// `floor(fraction * points)`, at least 1. The paper uses at most 2 %.
    Fraction(f64),
    /// Exactly this many.
    Fixed(usize),
}

impl ClusterCount {
    /// The number of clusters for `points` training differences.
    pub fn resolve(&self, points: usize) -> usize {
        match *self {
            ClusterCount::Fraction(f) => ((f * points as f64).floor() as usize).max(1),
            ClusterCount::Fixed(k) => k,
        }
    }
}

/// How a model turns posture into translation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// The paper's translation manifold: the nearest cluster's map of the posture change.
    #[default]
    Manifold,
    /// Contact odometry: the pelvis moves by minus the supporting foot's motion relative to it
    /// (forward kinematics of the leg devices and the segment lengths).
    Contact,
    /// Per cluster, a learned blend of contact odometry and the manifold.
    Hybrid,
}

impl Method {
    /// True for the paper's method (the default, left out of a stored model's parameters).
    pub fn is_manifold(&self) -> bool {
        *self == Method::Manifold
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Method::Manifold => "manifold",
            Method::Contact => "contact",
            Method::Hybrid => "hybrid",
        })
    }
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "manifold" => Ok(Method::Manifold),
            "contact" => Ok(Method::Contact),
            "hybrid" => Ok(Method::Hybrid),
            _ => Err(format!(
                "unknown method {s:?}: expected manifold, contact or hybrid"
            )),
        }
    }
}

/// Training parameters. `Default` is the paper's method (BENCHMARK.md, "Method defaults").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainParams {
    /// How translation is produced (the paper's manifold by default; left out of the stored
    /// parameters then, so models trained before the choice existed read back unchanged).
    #[serde(skip_serializing_if = "Method::is_manifold")]
    pub method: Method,
    /// Posture encoding.
    pub features: FeatureEncoding,
    /// Latent dimension d (paper: 3).
    pub latent_dim: usize,
    /// Number of clusters (paper: 2 % of the points).
    pub clusters: ClusterCount,
    /// k-means restarts; the lowest inertia wins.
    pub kmeans_restarts: usize,
    /// Lloyd iterations per restart at most.
    pub kmeans_max_iter: usize,
    /// The k-means algorithm: `classic` (the default: k-means++ seeding, Lloyd to an absolute
    /// tolerance; every model trained before the choice existed, which is what a stored value
    /// without the field means) or `scalable` (k-means|| seeding, Hamerly-accelerated Lloyd
    /// stopping on a relative tolerance, all cores).
    #[serde(default = "KMeansAlgorithm::legacy")]
    pub kmeans_algorithm: KMeansAlgorithm,
    /// Seed of every random choice in training.
    pub seed: u64,
    /// Centre posture differences before projecting (off: equation 11 projects uncentred).
    pub centre: bool,
    /// Add an intercept to each cluster's map (off in the paper).
    pub intercept: bool,
    /// Ridge regularisation strength (0: plain least squares as the paper).
    pub ridge: f64,
    /// Intervals longer than this many seconds are gaps: not trained on, and not integrated by the
    /// tracker.
    pub max_gap_s: f64,
}

impl Default for TrainParams {
    fn default() -> Self {
        TrainParams {
            method: Method::Manifold,
            features: FeatureEncoding::Euler,
            latent_dim: 3,
            clusters: ClusterCount::Fraction(0.02),
            kmeans_restarts: 5,
            kmeans_max_iter: 100,
            kmeans_algorithm: DEFAULT_KMEANS_ALGORITHM,
            seed: 0,
            centre: false,
            intercept: false,
            ridge: 0.0,
            max_gap_s: 1.0,
        }
    }
}

/// The k-means algorithm of new trainings (docs/decisions.md, "k-means default").
pub const DEFAULT_KMEANS_ALGORITHM: KMeansAlgorithm = KMeansAlgorithm::Classic;

/// A parameter that is wrong whatever the data.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ParamError {
    #[error("latent_dim must be at least 1")]
    ZeroLatentDim,
    #[error("clusters: fraction must be in (0, 1], got {0}")]
    BadClusterFraction(f64),
    #[error("clusters: a fixed count must be at least 1")]
    ZeroClusters,
    #[error("kmeans_restarts must be at least 1")]
    ZeroRestarts,
    #[error("kmeans_max_iter must be at least 1")]
    ZeroIterations,
    #[error("ridge must be a finite number >= 0, got {0}")]
    BadRidge(f64),
    #[error("max_gap_s must be a finite number > 0, got {0}")]
    BadMaxGap(f64),
}

impl TrainParams {
    /// Sets the feature encoding.
    pub fn features(mut self, f: FeatureEncoding) -> Self {
        self.features = f;
        self
    }
    /// Sets the latent dimension.
    pub fn latent_dim(mut self, d: usize) -> Self {
        self.latent_dim = d;
        self
    }
    /// Sets the number of clusters.
    pub fn clusters(mut self, c: ClusterCount) -> Self {
        self.clusters = c;
        self
    }
    /// Sets the k-means algorithm.
    pub fn kmeans_algorithm(mut self, a: KMeansAlgorithm) -> Self {
        self.kmeans_algorithm = a;
        self
    }
    /// Sets the seed.
    pub fn seed(mut self, s: u64) -> Self {
        self.seed = s;
        self
    }

    /// Checks the parameters on their own.
    pub fn check(&self) -> Result<(), ParamError> {
        if self.latent_dim == 0 {
            return Err(ParamError::ZeroLatentDim);
        }
        match self.clusters {
            ClusterCount::Fraction(f) if !(f > 0.0 && f <= 1.0) => {
                return Err(ParamError::BadClusterFraction(f));
            }
            ClusterCount::Fixed(0) => return Err(ParamError::ZeroClusters),
            _ => {}
        }
        if self.kmeans_restarts == 0 {
            return Err(ParamError::ZeroRestarts);
        }
        if self.kmeans_max_iter == 0 {
            return Err(ParamError::ZeroIterations);
        }
        if !(self.ridge.is_finite() && self.ridge >= 0.0) {
            return Err(ParamError::BadRidge(self.ridge));
        }
        if !(self.max_gap_s.is_finite() && self.max_gap_s > 0.0) {
            return Err(ParamError::BadMaxGap(self.max_gap_s));
        }
        Ok(())
    }
}

/// Why training failed on the given data.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum FitError {
    #[error("invalid parameters: {0}")]
    Param(#[from] ParamError),
    #[error("no training sessions were given")]
    NoSessions,
    #[error("training session {index}: {source}")]
    Session {
        index: usize,
        #[source]
        source: SessionError,
    },
    #[error("training session {index}: {source}")]
    Features {
        index: usize,
        #[source]
        source: FeatureError,
    },
    #[error(
        "not enough training data: {points} posture differences, at least {needed} are needed for {reason}"
    )]
    NotEnoughSamples {
        points: usize,
        needed: usize,
        reason: String,
    },
    #[error("latent_dim {latent} exceeds the posture dimension {input}")]
    LatentDimTooLarge { latent: usize, input: usize },
    #[error("PCA failed: {0}")]
    Pca(#[from] PcaError),
    #[error("k-means failed: {0}")]
    KMeans(#[from] KMeansError),
    /// The fitted model does not pass its own checks (a backstop).
    #[error("training produced an invalid model: {0}")]
    Invalid(String),
    /// Contact odometry (the `contact` and `hybrid` methods) cannot be set up on a session.
    #[error("training session {index}: {message}")]
    Contact { index: usize, message: String },
    /// The fit produced a NaN or infinite number (training data whose arithmetic overflows);
    /// no model is returned.
    #[error(
        "training produced a non-finite number at {field} ({value}); the training data is out of range"
    )]
    NonFinite { field: String, value: f64 },
}

/// One cluster of the manifold and its translation map.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClusterModel {
    /// Centre in the latent space (length d).
    pub centre: Vec<f64>,
    /// Training points in the cluster.
    pub size: usize,
    /// The map W (equation 16), 3 x p row-major with p = d (+1 with an intercept, last column):
    /// the body-frame velocity is `W [phi; 1]`.
    pub weights: Vec<f64>,
    /// Numerical rank of the cluster's design matrix (less than p: rank-deficient).
    pub rank: usize,
    /// Residual RMS per axis on the cluster's own points, m/s.
    pub residual_rms: [f64; 3],
}

/// What training saw and achieved.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainingSummary {
    /// Sessions trained on.
    pub sessions: usize,
    /// Frames in them.
    pub frames: usize,
    /// Posture differences (training points) used.
    pub points: usize,
    /// Intervals skipped as gaps (longer than `max_gap_s`).
    pub gaps_skipped: usize,
    /// Posture dimension D.
    pub input_dim: usize,
    /// Latent dimension d.
    pub latent_dim: usize,
    /// Fraction of posture-difference variance the d components explain.
    pub explained_variance: f64,
    /// Clusters asked for.
    pub clusters_requested: usize,
    /// Clusters in the model (empty ones dropped).
    pub clusters: usize,
    /// Clusters that ended empty and were dropped.
    pub empty_clusters_dropped: usize,
    /// Clusters re-seeded after going empty during k-means.
    pub reseeded_clusters: usize,
    /// Indices (in the model) of clusters whose design was rank-deficient.
    pub rank_deficient_clusters: Vec<usize>,
    /// k-means inertia of the kept run.
    pub kmeans_inertia: f64,
    /// Training-set RMS error of the predicted body-frame velocity per axis, m/s.
    pub training_rmse_m_per_s: [f64; 3],
    /// Training-set mean step error `|dt (v_hat - v)|`, metres.
    pub training_mean_step_error_m: f64,
    /// Contact odometry's figures (the `contact` and `hybrid` methods): the segment-length fit
    /// and the training errors of each estimate.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub contact: Option<super::hybrid::ContactSummary>,
}

/// A fitted translation manifold: everything the tracker needs, plus how it was made.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TranslationModel {
    /// [`MODEL_FORMAT_VERSION`] when written by this build.
    pub format_version: u32,
    /// The parameters it was trained with.
    pub params: TrainParams,
    /// The feature computation (devices, encoding, segment lengths).
    pub features: FeatureSpec,
    /// PCA basis, mean and explained variance.
    pub pca: Pca,
    /// Clusters with their maps.
    pub clusters: Vec<ClusterModel>,
    /// Training summary.
    pub summary: TrainingSummary,
    /// Contact odometry and the hybrid's blends (the `contact` and `hybrid` methods).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub contact: Option<super::hybrid::ContactModel>,
    /// The learned error model (uncertainty and novelty); `None` in models trained before it
    /// existed, whose estimates then carry a zero covariance.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error_model: Option<super::hybrid::ErrorModel>,
}

/// A model that cannot be used as it stands (after deserialising).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ModelError {
    #[error("model JSON: {0}")]
    Json(String),
    #[error("unsupported model format version {0}, this build reads {MODEL_FORMAT_VERSION}")]
    Version(u32),
    #[error("inconsistent model: {0}")]
    Inconsistent(String),
    /// A NaN or infinite number; `field` is its path, such as `clusters[3].weights[2]`.
    #[error("model: {field} must be a finite number, got {value}")]
    NonFinite { field: String, value: f64 },
}

/// The first non-finite number among `values`, as `(name[k], value)`.
fn first_non_finite_in<'a>(
    name: &str,
    values: impl IntoIterator<Item = &'a f64>,
) -> Option<(String, f64)> {
    values
        .into_iter()
        .enumerate()
        .find(|(_, v)| !v.is_finite())
        .map(|(k, v)| (format!("{name}[{k}]"), *v))
}

impl TranslationModel {
    /// Number of weights per output row: d, plus 1 with an intercept.
    pub fn map_width(&self) -> usize {
        self.pca.dim_out + usize::from(self.params.intercept)
    }

    /// The path and value of the first NaN or infinite number anywhere in the model (parameters,
    /// feature spec, PCA, clusters, summary), such as `("clusters[3].weights[2]", NaN)`.
    pub fn first_non_finite(&self) -> Option<(String, f64)> {
        let scalar = |name: &str, v: f64| (!v.is_finite()).then(|| (name.to_string(), v));
        let p = &self.params;
        if let Some(bad) = scalar("params.ridge", p.ridge)
            .or_else(|| scalar("params.max_gap_s", p.max_gap_s))
            .or_else(|| match p.clusters {
                ClusterCount::Fraction(f) => scalar("params.clusters.fraction", f),
                ClusterCount::Fixed(_) => None,
            })
        {
            return Some(bad);
        }
        if let Some(l) = &self.features.segment_lengths {
            for (name, v) in [
                ("hip_width", l.hip_width),
                ("thigh", l.thigh),
                ("shank", l.shank),
                ("foot", l.foot),
            ] {
                if let Some(bad) = scalar(&format!("features.segment_lengths.{name}"), v) {
                    return Some(bad);
                }
            }
        }
        let pca = &self.pca;
        if let Some(bad) = first_non_finite_in("pca.mean", &pca.mean)
            .or_else(|| first_non_finite_in("pca.basis", &pca.basis))
            .or_else(|| first_non_finite_in("pca.eigenvalues", &pca.eigenvalues))
            .or_else(|| {
                first_non_finite_in(
                    "pca.explained_variance_ratio",
                    &pca.explained_variance_ratio,
                )
            })
        {
            return Some(bad);
        }
        for (i, c) in self.clusters.iter().enumerate() {
            if let Some(bad) = first_non_finite_in(&format!("clusters[{i}].centre"), &c.centre)
                .or_else(|| first_non_finite_in(&format!("clusters[{i}].weights"), &c.weights))
                .or_else(|| {
                    first_non_finite_in(&format!("clusters[{i}].residual_rms"), &c.residual_rms)
                })
            {
                return Some(bad);
            }
        }
        let m = &self.summary;
        scalar("summary.explained_variance", m.explained_variance)
            .or_else(|| scalar("summary.kmeans_inertia", m.kmeans_inertia))
            .or_else(|| {
                first_non_finite_in("summary.training_rmse_m_per_s", &m.training_rmse_m_per_s)
            })
            .or_else(|| {
                scalar(
                    "summary.training_mean_step_error_m",
                    m.training_mean_step_error_m,
                )
            })
    }

    /// Checks the internal consistency of the model: version, dimensions, and every number
    /// finite ([`ModelError::NonFinite`] names the first that is not, see
    /// [`TranslationModel::first_non_finite`]).
    pub fn validate(&self) -> Result<(), ModelError> {
        if self.format_version != MODEL_FORMAT_VERSION {
            return Err(ModelError::Version(self.format_version));
        }
        let bad = |m: String| Err(ModelError::Inconsistent(m));
        let (dim, d) = (self.pca.dim_in, self.pca.dim_out);
        if dim != self.features.dim() {
            return bad(format!(
                "PCA input {dim} but features give {}",
                self.features.dim()
            ));
        }
        if d == 0 || d > dim || self.pca.basis.len() != dim * d || self.pca.mean.len() != dim {
            return bad("PCA basis has the wrong shape".into());
        }
        if self.clusters.is_empty() {
            return bad("no clusters".into());
        }
        if self.features.heading_device >= self.features.devices.len() {
            return bad("heading device out of range".into());
        }
        let p = self.map_width();
        for (i, c) in self.clusters.iter().enumerate() {
            if c.centre.len() != d || c.weights.len() != 3 * p {
                return bad(format!("cluster {i} has the wrong shape"));
            }
        }
        let k = self.clusters.len();
        match (self.params.method, &self.contact) {
            (Method::Manifold, None) => {}
            (Method::Manifold, Some(_)) => {
                return bad("a manifold model with a contact part".into());
            }
            (_, None) => {
                return bad(format!(
                    "a {} model without its contact part",
                    self.params.method
                ));
            }
            (m, Some(c)) => {
                let n = self.features.devices.len();
                if c.spec.devices.iter().any(|&i| i >= n) {
                    return bad("contact: device index out of range".into());
                }
                c.spec
                    .lengths
                    .validate()
                    .map_err(|e| ModelError::Inconsistent(format!("contact: {e}")))?;
                if !(c.spec.switch_margin_m.is_finite() && c.spec.switch_margin_m >= 0.0) {
                    return bad("contact: switch_margin_m must be finite and >= 0".into());
                }
                let want = if m == Method::Hybrid { k } else { 0 };
                if c.blend.len() != want {
                    return bad(format!(
                        "contact: {} blends for {k} clusters",
                        c.blend.len()
                    ));
                }
                for (i, b) in c.blend.iter().enumerate() {
                    if let Some((f, v)) = first_non_finite_in(
                        &format!("contact.blend[{i}]"),
                        b.contact.iter().chain(&b.manifold),
                    ) {
                        return Err(ModelError::NonFinite { field: f, value: v });
                    }
                }
            }
        }
        if let Some(e) = &self.error_model {
            if e.clusters.len() != k {
                return bad(format!(
                    "error model: {} clusters for {k}",
                    e.clusters.len()
                ));
            }
            for (i, c) in e.clusters.iter().enumerate() {
                let [xx, xy, yy] = c.velocity_moments;
                let ok = [xx, xy, yy, c.spread].iter().all(|v| v.is_finite())
                    && xx >= 0.0
                    && yy >= 0.0
                    && xy * xy <= xx * yy * (1.0 + 1e-9)
                    && c.spread > 0.0
                    && c.gain.is_finite()
                    && c.gain > 0.0;
                if !ok {
                    return bad(format!(
                        "error model: cluster {i} needs finite moments forming a covariance and a positive spread"
                    ));
                }
            }
            if !(e.correlation_gain.is_finite() && e.correlation_gain > 0.0) {
                return bad("error model: correlation_gain must be finite and > 0".into());
            }
            if e.novelty_threshold.is_nan() || e.novelty_threshold < 0.0 {
                return bad("error model: novelty_threshold must be >= 0".into());
            }
        }
        if let Some((field, value)) = self.first_non_finite() {
            return Err(ModelError::NonFinite { field, value });
        }
        Ok(())
    }

    /// The model as JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a model always serialises")
    }

    /// Reads and validates a model from JSON.
    pub fn from_json(text: &str) -> Result<TranslationModel, ModelError> {
        let m: TranslationModel =
            serde_json::from_str(text).map_err(|e| ModelError::Json(e.to_string()))?;
        m.validate()?;
        Ok(m)
    }
}

/// Training stages, reported to a progress callback.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    Features,
    Pca,
    Clustering,
    Regression,
    Summary,
}

/// The training pairs: normalised posture differences and body-frame velocities.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainingPairs {
    /// Posture differences per second, n x D.
    pub dpi: DMatrix<f64>,
    /// Body-frame velocities, n x 3.
    pub dp: DMatrix<f64>,
    /// Interval lengths, n.
    pub dt: Vec<f64>,
    /// Intervals skipped as gaps.
    pub gaps_skipped: usize,
    /// Frames read.
    pub frames: usize,
}

/// Builds the training pairs of equations 6-8 from validated sessions.
pub fn training_pairs(
    spec: &FeatureSpec,
    sessions: &[&CaptureSession],
    max_gap_s: f64,
) -> TrainingPairs {
    let dim = spec.dim();
    let mut dpi = Vec::new();
    let mut dp = Vec::new();
    let mut dts = Vec::new();
    let mut gaps = 0;
    let mut frames = 0;
    let mut prev = vec![0.0; dim];
    let mut cur = vec![0.0; dim];
    let mut diff = vec![0.0; dim];
    for s in sessions {
        frames += s.frames.len();
        let h0 = spec.heading(&s.frames[0].orientations, s.frames[0].heading);
        spec.posture_into(&s.frames[0].orientations, &mut prev);
        let mut h_prev = h0;
        for w in s.frames.windows(2) {
            let (a, b) = (&w[0], &w[1]);
            let h = spec.heading(&b.orientations, b.heading);
            spec.posture_into(&b.orientations, &mut cur);
            let dt = b.t - a.t;
            if dt > max_gap_s {
                gaps += 1;
            } else {
                spec.diff_into(&prev, &cur, dt, &mut diff);
                dpi.extend_from_slice(&diff);
                let (pa, pb) = (
                    a.position.expect("validated"),
                    b.position.expect("validated"),
                );
                let world = [pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2]];
                let body = rotate_z(world, -h_prev);
                dp.extend(body.iter().map(|v| v / dt));
                dts.push(dt);
            }
            std::mem::swap(&mut prev, &mut cur);
            h_prev = h;
        }
    }
    let n = dts.len();
    TrainingPairs {
        dpi: DMatrix::from_row_slice(n, dim, &dpi),
        dp: DMatrix::from_row_slice(n, 3, &dp),
        dt: dts,
        gaps_skipped: gaps,
        frames,
    }
}

/// Trains a model on `sessions` (all with the same devices, each with ground truth).
pub fn train(
    sessions: &[&CaptureSession],
    params: &TrainParams,
) -> Result<TranslationModel, FitError> {
    train_with_progress(sessions, params, &mut |_, _| {})
}

/// The points training clusters: the PCA projection of the posture differences of `sessions`
/// (row-major, `n x d`), with what the rest of training needs.
struct Latent {
    spec: FeatureSpec,
    dim: usize,
    d: usize,
    n: usize,
    k_req: usize,
    pairs: TrainingPairs,
    pca: Pca,
    phi: DMatrix<f64>,
    pts: Vec<f64>,
}

/// The latent points k-means clusters when training on `sessions` with `params` (row-major,
/// `n x d`), and the number of clusters it asks for: for comparing clusterings on the very points
/// training uses (`benches/kmeans.rs`).
pub fn latent_points(
    sessions: &[&CaptureSession],
    params: &TrainParams,
) -> Result<(Vec<f64>, usize, usize), FitError> {
    let l = latent(sessions, params, &mut |_, _| {})?;
    Ok((l.pts, l.d, l.k_req))
}

fn latent(
    sessions: &[&CaptureSession],
    params: &TrainParams,
    progress: &mut dyn FnMut(Stage, f64),
) -> Result<Latent, FitError> {
    params.check()?;
    let first = *sessions.first().ok_or(FitError::NoSessions)?;
    progress(Stage::Features, 0.0);
    for (index, s) in sessions.iter().enumerate() {
        s.validate_for_training()
            .map_err(|source| FitError::Session { index, source })?;
    }
    let spec = FeatureSpec::for_session(params.features, first)
        .map_err(|source| FitError::Features { index: 0, source })?;
    for (index, s) in sessions.iter().enumerate().skip(1) {
        spec.check_session(s)
            .map_err(|source| FitError::Features { index, source })?;
    }
    let dim = spec.dim();
    let d = params.latent_dim;
    if d > dim {
        return Err(FitError::LatentDimTooLarge {
            latent: d,
            input: dim,
        });
    }
    let pairs = training_pairs(&spec, sessions, params.max_gap_s);
    let n = pairs.dt.len();
    let k_req = params.clusters.resolve(n);
    let needed = (d + 1).max(k_req).max(2);
    if n < needed {
        return Err(FitError::NotEnoughSamples {
            points: n,
            needed,
            reason: format!("PCA to {d} dimensions and {k_req} clusters"),
        });
    }
    progress(Stage::Pca, 0.2);
    let pca = Pca::fit(&pairs.dpi, d)?;
    let phi = pca.project(&pairs.dpi, params.centre);
    progress(Stage::Clustering, 0.35);
    // Row-major copy of the latent points for k-means.
    let mut pts = Vec::with_capacity(n * d);
    for r in 0..n {
        for c in 0..d {
            pts.push(phi[(r, c)]);
        }
    }
    Ok(Latent {
        spec,
        dim,
        d,
        n,
        k_req,
        pairs,
        pca,
        phi,
        pts,
    })
}

/// [`train`], reporting each stage and the fraction done (0 to 1) to `progress`: the paper's
/// fit, then what the method adds and the error model ([`super::hybrid::complete`]).
pub fn train_with_progress(
    sessions: &[&CaptureSession],
    params: &TrainParams,
    progress: &mut dyn FnMut(Stage, f64),
) -> Result<TranslationModel, FitError> {
    let (mut model, pairs) = fit_manifold(sessions, params, progress)?;
    progress(Stage::Summary, 0.97);
    let fold =
        |s: &[&CaptureSession], p: &TrainParams| fit_manifold(s, p, &mut |_, _| {}).map(|(m, _)| m);
    super::hybrid::complete(&mut model, sessions, params, &pairs, &fold)?;
    if let Some((field, value)) = model.first_non_finite() {
        return Err(FitError::NonFinite { field, value });
    }
    model
        .validate()
        .map_err(|e| FitError::Invalid(e.to_string()))?;
    progress(Stage::Summary, 1.0);
    Ok(model)
}

/// The paper's fit (sections 3.2.1): the manifold and its maps, and the training pairs.
fn fit_manifold(
    sessions: &[&CaptureSession],
    params: &TrainParams,
    progress: &mut dyn FnMut(Stage, f64),
) -> Result<(TranslationModel, TrainingPairs), FitError> {
    let Latent {
        spec,
        dim,
        d,
        n,
        k_req,
        pairs,
        pca,
        phi,
        pts,
    } = latent(sessions, params, progress)?;
    let p = d + usize::from(params.intercept);
    // Clustering takes most of the time: report each k-means restart (0.35 to 0.8).
    let km = kmeans_with_progress(
        &pts,
        d,
        &KMeansParams {
            k: k_req,
            restarts: params.kmeans_restarts,
            max_iter: params.kmeans_max_iter,
            tol: params.kmeans_algorithm.default_tol(),
            seed: params.seed,
            algorithm: params.kmeans_algorithm,
            threads: 0,
        },
        &mut |f| progress(Stage::Clustering, 0.35 + 0.45 * f),
    )?;
    progress(Stage::Regression, 0.8);
    // Drop clusters that ended empty; remap labels.
    let mut remap = vec![usize::MAX; k_req];
    let mut kept = Vec::new();
    for (c, &size) in km.sizes.iter().enumerate() {
        if size > 0 {
            remap[c] = kept.len();
            kept.push(c);
        }
    }
    let labels: Vec<usize> = km.labels.iter().map(|&l| remap[l]).collect();
    let mut members: Vec<Vec<usize>> = vec![Vec::new(); kept.len()];
    for (i, &l) in labels.iter().enumerate() {
        members[l].push(i);
    }
    let unpenalised: Vec<usize> = if params.intercept { vec![d] } else { vec![] };
    let mut clusters = Vec::with_capacity(kept.len());
    let mut rank_deficient = Vec::new();
    let mut pred = DMatrix::zeros(n, 3);
    for (ci, (&orig, rows)) in kept.iter().zip(&members).enumerate() {
        let x = DMatrix::from_fn(
            rows.len(),
            p,
            |r, c| {
                if c < d { phi[(rows[r], c)] } else { 1.0 }
            },
        );
        let y = DMatrix::from_fn(rows.len(), 3, |r, c| pairs.dp[(rows[r], c)]);
        let fit = lstsq::solve(&x, &y, params.ridge, &unpenalised);
        if fit.rank < p {
            rank_deficient.push(ci);
        }
        let yhat = &x * &fit.weights;
        for (r, &row) in rows.iter().enumerate() {
            for c in 0..3 {
                pred[(row, c)] = yhat[(r, c)];
            }
        }
        // weights is p x 3; store W as 3 x p row-major.
        let mut w = vec![0.0; 3 * p];
        for a in 0..3 {
            for j in 0..p {
                w[a * p + j] = fit.weights[(j, a)];
            }
        }
        clusters.push(ClusterModel {
            centre: km.centres[orig * d..(orig + 1) * d].to_vec(),
            size: rows.len(),
            weights: w,
            rank: fit.rank,
            residual_rms: [
                fit.residual_rms[0],
                fit.residual_rms[1],
                fit.residual_rms[2],
            ],
        });
    }
    progress(Stage::Summary, 0.95);
    let err = &pred - &pairs.dp;
    let rmse = [0, 1, 2].map(|c| (err.column(c).norm_squared() / n as f64).sqrt());
    let step = (0..n).map(|r| pairs.dt[r] * err.row(r).norm()).sum::<f64>() / n as f64;
    let summary = TrainingSummary {
        sessions: sessions.len(),
        frames: pairs.frames,
        points: n,
        gaps_skipped: pairs.gaps_skipped,
        input_dim: dim,
        latent_dim: d,
        explained_variance: pca.explained_variance(),
        clusters_requested: k_req,
        clusters: clusters.len(),
        empty_clusters_dropped: k_req - clusters.len(),
        reseeded_clusters: km.reseeded,
        rank_deficient_clusters: rank_deficient,
        kmeans_inertia: km.inertia,
        training_rmse_m_per_s: rmse,
        training_mean_step_error_m: step,
        contact: None,
    };
    let model = TranslationModel {
        format_version: MODEL_FORMAT_VERSION,
        params: params.clone(),
        features: spec,
        pca,
        clusters,
        summary,
        contact: None,
        error_model: None,
    };
    // Validated sessions keep every number in range, so this is a backstop: never hand out (or
    // store) a model that the tracker would turn into NaN positions.
    if let Some((field, value)) = model.first_non_finite() {
        return Err(FitError::NonFinite { field, value });
    }
    Ok((model, pairs))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::session::Orientation;
    use crate::core::session::tests::tiny_session;

    #[test]
    fn parameters_are_checked_before_data() {
        let bad = [
            TrainParams::default().latent_dim(0),
            TrainParams::default().clusters(ClusterCount::Fraction(0.0)),
            TrainParams::default().clusters(ClusterCount::Fraction(1.5)),
            TrainParams::default().clusters(ClusterCount::Fixed(0)),
            TrainParams {
                ridge: -1.0,
                ..Default::default()
            },
            TrainParams {
                max_gap_s: f64::NAN,
                ..Default::default()
            },
        ];
        for p in bad {
            assert!(matches!(train(&[], &p), Err(FitError::Param(_))), "{p:?}");
        }
        assert_eq!(
            train(&[], &TrainParams::default()),
            Err(FitError::NoSessions)
        );
        assert_eq!(ClusterCount::Fraction(0.02).resolve(3383), 67);
        assert_eq!(ClusterCount::Fraction(0.02).resolve(10), 1);
    }

    #[test]
    fn too_little_data_is_a_clear_error() {
        let s = tiny_session(12); // 11 differences
        let e = train(
            &[&s],
            &TrainParams::default().clusters(ClusterCount::Fixed(20)),
        )
        .unwrap_err();
        assert!(
            matches!(
                e,
                FitError::NotEnoughSamples {
                    points: 11,
                    needed: 20,
                    ..
                }
            ),
            "{e}"
        );
        let short = tiny_session(5);
        let e = train(&[&short], &TrainParams::default()).unwrap_err();
        assert!(matches!(e, FitError::Session { index: 0, .. }), "{e}");
        assert!(e.to_string().contains("too short to train on"));
    }

    /// Progress runs from 0 to 1 without going back, through the stages in order, with one
    /// clustering report per k-means restart.
    #[test]
    fn progress_is_monotonic_and_reports_each_restart() {
        let s = tiny_session(60);
        let mut seen: Vec<(Stage, f64)> = Vec::new();
        train_with_progress(
            &[&s],
            &TrainParams::default().clusters(ClusterCount::Fixed(3)),
            &mut |st, f| seen.push((st, f)),
        )
        .unwrap();
        assert_eq!(seen.first().unwrap().1, 0.0);
        assert_eq!(seen.last().unwrap().1, 1.0);
        assert!(seen.windows(2).all(|w| w[0].1 <= w[1].1), "{seen:?}");
        let clustering = seen
            .iter()
            .filter(|(st, _)| *st == Stage::Clustering)
            .count();
        assert_eq!(clustering, 1 + TrainParams::default().kmeans_restarts);
        let last_clustering = seen
            .iter()
            .rev()
            .find(|(st, _)| *st == Stage::Clustering)
            .unwrap();
        assert!((last_clustering.1 - 0.8).abs() < 1e-12);
    }

    /// A position of 1e308 passed validation (it is finite), and training then divided its
    /// difference by dt into infinities and NaNs and returned a model full of them. Now the
    /// session is refused, naming the field.
    #[test]
    fn training_on_data_that_would_overflow_is_refused_naming_the_field() {
        let mut s = tiny_session(60);
        s.frames[7].position = Some([1e308, 0.0, 1.0]);
        let e = train(
            &[&s],
            &TrainParams::default().clusters(ClusterCount::Fixed(3)),
        )
        .unwrap_err();
        match &e {
            FitError::Session { index: 0, source } => {
                assert_eq!(source.field(), "frames[7].position[0]", "{e}");
                assert_eq!(source.frame_index(), Some(7));
            }
            e => panic!("{e}"),
        }
        let mut s = tiny_session(60);
        s.frames[20].orientations[1] = Orientation::Euler([0.0, 1e308, 0.0]);
        let e = train(&[&s], &TrainParams::default()).unwrap_err();
        assert!(
            matches!(&e, FitError::Session { source, .. } if source.field() == "frames[20].orientations[1][1]"),
            "{e}"
        );
    }

    /// `validate` (run on every stored model that is loaded) refuses a NaN or an infinity
    /// anywhere in the model, naming where it is; it used to look at the clusters' centres and
    /// weights and the PCA basis and mean only.
    #[test]
    fn a_model_with_a_non_finite_number_is_refused_naming_where() {
        let s = tiny_session(60);
        let model = train(
            &[&s],
            &TrainParams::default().clusters(ClusterCount::Fixed(3)),
        )
        .unwrap();
        assert_eq!(model.validate(), Ok(()));
        assert_eq!(model.first_non_finite(), None);
        type Edit = fn(&mut TranslationModel);
        let cases: [(Edit, &str); 7] = [
            (
                |m| m.clusters[0].weights[2] = f64::NAN,
                "clusters[0].weights[2]",
            ),
            (
                |m| m.clusters[0].centre[0] = f64::INFINITY,
                "clusters[0].centre[0]",
            ),
            (
                |m| m.clusters[0].residual_rms[1] = f64::NAN,
                "clusters[0].residual_rms[1]",
            ),
            (
                |m| m.pca.eigenvalues[0] = f64::INFINITY,
                "pca.eigenvalues[0]",
            ),
            (
                |m| m.pca.explained_variance_ratio[0] = f64::NAN,
                "pca.explained_variance_ratio[0]",
            ),
            (
                |m| m.summary.kmeans_inertia = f64::NAN,
                "summary.kmeans_inertia",
            ),
            (|m| m.params.ridge = f64::NAN, "params.ridge"),
        ];
        for (edit, field) in cases {
            let mut m = model.clone();
            edit(&mut m);
            match m.validate() {
                Err(ModelError::NonFinite { field: f, .. }) => assert_eq!(f, field),
                other => panic!("{field}: {other:?}"),
            }
            let e = m.validate().unwrap_err().to_string();
            assert!(e.contains(field) && e.contains("finite"), "{e}");
        }
    }
}
