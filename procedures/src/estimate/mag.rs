//! Magnetometer calibration: the ellipsoid fit (no attitude), the table-referenced fit (the table gives the
//! attitude of every static step), tilt-compensated heading, and the heading error a calibration leaves over
//! a 360° sweep. Pure math, no I/O.
//!
//! **Model.** Everything is in the accelerometer/IMU frame I of [`crate::geometry::frames`]. At a static attitude the
//! true field in I is
//!
//! ```text
//! h_I = R_LIᵀ · h_L          h_L = site.magnetic.enu_ut() (ENU, µT),  R_LI = frames::imu_in_level(site, mount, angles)
//! ```
//!
//! and the magnetometer reads
//!
//! ```text
//! m = S · C · h_I + b + noise          A = S · C
//! ```
//!
//! - `b`, the hard iron, µT (`hard_iron_ut`);
//! - `C`, the alignment: the rotation that takes I components to magnetometer-axis components,
//!   `C = Rotation3::from_scaled_axis(alignment_mrad / 1000)` (`alignment_mrad`, a rotation vector);
//! - `S`, the soft iron, symmetric positive definite and dimensionless (scale factors included; `I` is a
//!   perfect magnetometer), row-major in `soft_iron`.
//!
//! Any non-singular `A` with `det A > 0` splits uniquely so: the left polar decomposition `S = (A Aᵀ)^½`,
//! `C = S⁻¹ A`. Compensation inverts the model: `ĥ_I = A⁻¹ (m − b)`.
//!
//! **Ellipsoid fit** ([`fit_ellipsoid`]), for data without attitude: `|h_I|` is the same everywhere, so the
//! readings lie on the ellipsoid `(m − b)ᵀ S⁻² (m − b) = F²` (C drops out: `|C h| = |h|`, so this fit
//! cannot see C and reports `C = I`). After centring on the points' mean and scaling by their RMS radius, a
//! 9-parameter algebraic least squares fits the quadric `xᵀ M x + 2 pᵀ x = 1` (the constant normalised to
//! 1, which is safe because the centroid of points on an ellipsoid is inside it, so the quadric does not pass
//! through the new origin). Then `b = −M⁻¹ p`, `Q = M / (1 + bᵀ M b)`, and `S = Q^−½ / F` with `F` the
//! given field intensity or, without one, the mean `|m − b|`. Refused: fewer than 9 points, points on a plane
//! or a line (the scatter's smallest spread, naming the missing direction), a cap too small to tell hard from
//! soft iron (the condition number of the design), and a quadric that is not an ellipsoid.
//!
//! **Table-referenced fit** ([`fit_table`]): each static step gives `h_I` from the table attitude and the
//! mean reading `m`, so `m = A h_I + b` is linear in the 12 unknowns. Each magnetometer axis j is one
//! weighted least squares `m_j = a_jᵀ h + b_j` over the steps (weights `1/σ²` when every step carries its
//! σ, else its sample count, with the variance then scaled from the residuals). The axes' noises are taken
//! independent. `S` and `C` follow from the polar decomposition of `A`; their σ propagate the covariance of
//! `A` through a central-difference numerical Jacobian of the decomposition (the map is smooth wherever `A`
//! is non-singular). Refused when the field directions in I do not span 3-D (all attitudes about one axis put
//! every `h_I` on a cone, whose component along that axis never changes): the condition number of the
//! normalised design `[h_I/|h|, 1]` must stay below [`MAX_TABLE_CONDITION`].
//!
//! **Heading** ([`heading_deg`]): the true heading of the IMU x axis, degrees clockwise from true North, in
//! [0, 360). Up in I is the accelerometer's specific force `f/|f|`; magnetic North is the horizontal part of
//! the compensated field; the heading is `atan2(x·E, x·N)` with `E = N × Up`, plus the declination. The
//! truth for comparison is [`true_heading_deg`] of `R_LI`. [`heading_sweep_error`] is the measured less the
//! true heading, wrapped to (−180, 180], over a set of attitudes (a 360° outer-axis sweep: [`outer_sweep`]);
//! it reports the largest absolute and the RMS error.

use crate::geometry::frames::{self, AxisTriple, Mount};
use crate::geometry::site::Site;
use nalgebra::{DMatrix, DVector, Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

/// Errors of the magnetometer fits, the heading and the CSV input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MagError {
    #[error("{what}: {got} given, at least {need} needed")]
    TooFewPoints {
        what: &'static str,
        got: usize,
        need: usize,
    },
    #[error("{0}")]
    IllConditioned(String),
    #[error(
        "the fitted quadric is not an ellipsoid (its matrix has eigenvalues {eigenvalues:?}, not all of one sign): \
         the points do not lie on one closed surface; check for outliers, a magnetic disturbance that moved \
         during the measurement, or mixed units"
    )]
    NotEllipsoid { eigenvalues: [f64; 3] },
    #[error(
        "the fitted magnetometer matrix A has determinant {det:.4} ≤ 0: a magnetometer axis is inverted \
         relative to the IMU frame (left-handed axes); fix the axis signs before fitting"
    )]
    Reflection { det: f64 },
    #[error("{what} {index}: {message}")]
    BadInput {
        what: &'static str,
        index: usize,
        message: String,
    },
    #[error("line {line}: {message}")]
    Csv { line: usize, message: String },
    #[error("heading undefined: {0}")]
    HeadingUndefined(String),
    #[error("magnetometer calibration: {0}")]
    BadCalibration(String),
}

/// The condition number of the table fit's normalised design `[h_I/|h|, 1]` above which it is refused.
/// The 24 attitudes of the cube give about 2; an outer-axis-only set gives infinity.
pub const MAX_TABLE_CONDITION: f64 = 100.0;
/// The condition number of the ellipsoid fit's design (centred, scaled points) above which it is refused: the
/// points cover too small a part of the ellipsoid for hard and soft iron to be told apart. Readings spread
/// over the whole sphere give about 4, over a hemisphere 14, within 45° of one direction 60, within 30° 150
/// (where 0.03 µT of noise already moves the hard iron by 0.5 µT).
pub const MAX_ELLIPSOID_CONDITION: f64 = 100.0;
/// Points whose spread along some direction is below this fraction of their largest spread lie on a plane
/// (or a line) for the ellipsoid fit.
pub const MIN_SPREAD_RATIO: f64 = 0.05;
/// The horizontal part of the IMU x axis and of the field, as a fraction of the whole, below which the heading
/// is undefined (x within 0.6° of vertical; the field within 0.6° of vertical).
pub const MIN_HORIZONTAL: f64 = 0.01;

/// A magnetometer calibration: `m = S · C · h_I + b`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MagCalibration {
    /// b, µT, in magnetometer axes.
    pub hard_iron_ut: [f64; 3],
    /// S, row-major (`soft_iron[i][j]` = S_ij), symmetric positive definite, scale included; I is ideal.
    pub soft_iron: [[f64; 3]; 3],
    /// The rotation vector of C (I components to magnetometer components), mrad.
    pub alignment_mrad: [f64; 3],
    /// 1σ of every parameter in the same shape and units, when the fit knows it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma: Option<MagSigma>,
}

/// The 1σ uncertainties of a [`MagCalibration`], in its shape and units.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MagSigma {
    pub hard_iron_ut: [f64; 3],
    pub soft_iron: [[f64; 3]; 3],
    pub alignment_mrad: [f64; 3],
}

impl Default for MagCalibration {
    fn default() -> Self {
        Self::identity()
    }
}

impl MagCalibration {
    /// The ideal magnetometer: no hard iron, S = I, C = I.
    pub fn identity() -> Self {
        Self::from_parts(&Vector3::zeros(), &Matrix3::identity(), &Rotation3::identity())
    }

    pub fn from_parts(hard_iron_ut: &Vector3<f64>, soft_iron: &Matrix3<f64>, alignment: &Rotation3<f64>) -> Self {
        let s = soft_iron;
        MagCalibration {
            hard_iron_ut: [hard_iron_ut.x, hard_iron_ut.y, hard_iron_ut.z],
            soft_iron: [0, 1, 2].map(|i| [s[(i, 0)], s[(i, 1)], s[(i, 2)]]),
            alignment_mrad: (alignment.scaled_axis() * 1e3).into(),
            sigma: None,
        }
    }

    pub fn hard_iron(&self) -> Vector3<f64> {
        Vector3::from(self.hard_iron_ut)
    }

    pub fn soft_iron_matrix(&self) -> Matrix3<f64> {
        let s = &self.soft_iron;
        Matrix3::from_fn(|i, j| s[i][j])
    }

    /// C.
    pub fn alignment(&self) -> Rotation3<f64> {
        Rotation3::from_scaled_axis(Vector3::from(self.alignment_mrad) * 1e-3)
    }

    /// A = S · C.
    pub fn matrix(&self) -> Matrix3<f64> {
        self.soft_iron_matrix() * self.alignment().matrix()
    }

    /// The reading the model predicts for the true field `h_imu_ut` (no noise).
    pub fn reading_ut(&self, h_imu_ut: &Vector3<f64>) -> Vector3<f64> {
        self.matrix() * h_imu_ut + self.hard_iron()
    }

    /// Checks the values are finite and S is symmetric positive definite (a calibration read from a file).
    pub fn validate(&self) -> Result<(), MagError> {
        let all = self
            .hard_iron_ut
            .iter()
            .chain(self.soft_iron.iter().flatten())
            .chain(self.alignment_mrad.iter());
        if let Some(v) = all.clone().find(|v| !v.is_finite()) {
            return Err(MagError::BadCalibration(format!("a value is not finite ({v})")));
        }
        let s = self.soft_iron_matrix();
        let asym = (s - s.transpose()).abs().max();
        if asym > 1e-9 * s.abs().max().max(1.0) {
            return Err(MagError::BadCalibration(format!(
                "soft_iron is not symmetric (largest |S_ij − S_ji| = {asym:.3e})"
            )));
        }
        let eig = s.symmetric_eigen().eigenvalues;
        if eig.min() <= 0.0 {
            return Err(MagError::BadCalibration(format!(
                "soft_iron is not positive definite (eigenvalues {:.4}, {:.4}, {:.4})",
                eig[0], eig[1], eig[2]
            )));
        }
        Ok(())
    }

    /// The field in the IMU frame from a reading: `A⁻¹ (m − b)`. Call [`validate`](Self::validate) first on a
    /// calibration from outside (S positive definite makes A invertible).
    pub fn compensate(&self, m_ut: &Vector3<f64>) -> Vector3<f64> {
        let a_inv = self
            .matrix()
            .try_inverse()
            .unwrap_or_else(|| Matrix3::from_element(f64::NAN));
        a_inv * (m_ut - self.hard_iron())
    }
}

/// The left polar decomposition `A = S · C`: S symmetric positive definite, C a proper rotation.
pub fn polar_decomposition(a: &Matrix3<f64>) -> Result<(Matrix3<f64>, Rotation3<f64>), MagError> {
    let det = a.determinant();
    if !(det.is_finite() && det > 0.0) {
        return Err(MagError::Reflection { det });
    }
    let eig = (a * a.transpose()).symmetric_eigen();
    let sqrt = eig.eigenvalues.map(|l| l.max(0.0).sqrt());
    let s = eig.eigenvectors * Matrix3::from_diagonal(&sqrt) * eig.eigenvectors.transpose();
    let s = (s + s.transpose()) * 0.5;
    let s_inv = s.try_inverse().ok_or(MagError::Reflection { det })?;
    // C is orthogonal to rounding; from_matrix_unchecked keeps its derivative exact for the Jacobian.
    Ok((s, Rotation3::from_matrix_unchecked(s_inv * a)))
}

// ---------------------------------------------------------------------------------------------------------
// Ellipsoid fit

/// The ellipsoid fit's result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EllipsoidFit {
    /// b and S; C = I (this fit cannot see it); no σ.
    pub calibration: MagCalibration,
    /// The field intensity S is scaled to, µT.
    pub field_ut: f64,
    /// "given" or "mean-norm" (the mean |m − b|).
    pub field_source: &'static str,
    pub points: usize,
    /// `|S⁻¹ (m − b)| − F` over the points: RMS and largest absolute, µT.
    pub norm_residual_rms_ut: f64,
    pub norm_residual_max_ut: f64,
    /// Of the normalised design; refused above [`MAX_ELLIPSOID_CONDITION`].
    pub condition_number: f64,
}

fn fmt_dir(v: &Vector3<f64>) -> String {
    // The sign of an eigenvector is arbitrary: show the one with a positive largest component.
    let k = v.iamax();
    let v = if v[k] < 0.0 { -v } else { *v };
    let axis = ["x", "y", "z"];
    if v[k] > 0.99 {
        format!("the {} axis", axis[k])
    } else {
        format!("({:.2}, {:.2}, {:.2})", v.x, v.y, v.z)
    }
}

/// Eigen-decomposition of the scatter of points about their mean: (mean, RMS spread per direction ascending,
/// directions as columns).
fn scatter(points: &[Vector3<f64>]) -> (Vector3<f64>, Vector3<f64>, Matrix3<f64>) {
    let n = points.len() as f64;
    let mean = points.iter().sum::<Vector3<f64>>() / n;
    let cov = points
        .iter()
        .map(|p| (p - mean) * (p - mean).transpose())
        .sum::<Matrix3<f64>>()
        / n;
    let eig = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| eig.eigenvalues[i].total_cmp(&eig.eigenvalues[j]));
    let spread = Vector3::from_fn(|k, _| eig.eigenvalues[order[k]].max(0.0).sqrt());
    let dirs = Matrix3::from_columns(&order.map(|k| eig.eigenvectors.column(k).into_owned()));
    (mean, spread, dirs)
}

fn finite_points(what: &'static str, points: &[[f64; 3]]) -> Result<Vec<Vector3<f64>>, MagError> {
    points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            if p.iter().all(|v| v.is_finite()) {
                Ok(Vector3::from(*p))
            } else {
                Err(MagError::BadInput {
                    what,
                    index: i,
                    message: format!("the reading {p:?} is not finite"),
                })
            }
        })
        .collect()
}

/// The classic ellipsoid fit: hard and soft iron from the field norm, for readings without attitude (µT,
/// magnetometer axes). `field_ut`: the site's field intensity S is scaled to; `None`: the mean |m − b|.
pub fn fit_ellipsoid(points_ut: &[[f64; 3]], field_ut: Option<f64>) -> Result<EllipsoidFit, MagError> {
    const NEED: usize = 9;
    if points_ut.len() < NEED {
        return Err(MagError::TooFewPoints {
            what: "ellipsoid fit: readings (9 quadric coefficients)",
            got: points_ut.len(),
            need: NEED,
        });
    }
    if let Some(f) = field_ut {
        if !(f.is_finite() && f > 0.0) {
            return Err(MagError::BadInput {
                what: "ellipsoid fit: field intensity",
                index: 0,
                message: format!("{f} µT is not a positive number"),
            });
        }
    }
    let pts = finite_points("ellipsoid fit: reading", points_ut)?;
    let (mean, spread, dirs) = scatter(&pts);
    if spread[2] <= 0.0 {
        return Err(MagError::IllConditioned(
            "ellipsoid fit: every reading is the same: turn the unit through many directions".into(),
        ));
    }
    if spread[1] < MIN_SPREAD_RATIO * spread[2] {
        return Err(MagError::IllConditioned(format!(
            "ellipsoid fit: the readings lie on a line along {} (spread {:.3} µT across it against {:.3} µT \
             along it): turn the unit about two more axes",
            fmt_dir(&dirs.column(2).into_owned()),
            spread[1],
            spread[2]
        )));
    }
    if spread[0] < MIN_SPREAD_RATIO * spread[2] {
        return Err(MagError::IllConditioned(format!(
            "ellipsoid fit: the readings lie on a plane: they never move along {} of the magnetometer (spread \
             {:.3} µT against {:.3} µT in the plane), as when the unit turns about one axis only or through \
             small angles; add readings with that axis tilted",
            fmt_dir(&dirs.column(0).into_owned()),
            spread[0],
            spread[2]
        )));
    }
    let scale = (pts.iter().map(|p| (p - mean).norm_squared()).sum::<f64>() / pts.len() as f64).sqrt();
    let x: Vec<Vector3<f64>> = pts.iter().map(|p| (p - mean) / scale).collect();
    let d = DMatrix::from_fn(x.len(), 9, |r, c| {
        let v = &x[r];
        match c {
            0 => v.x * v.x,
            1 => v.y * v.y,
            2 => v.z * v.z,
            3 => 2.0 * v.x * v.y,
            4 => 2.0 * v.x * v.z,
            5 => 2.0 * v.y * v.z,
            6 => 2.0 * v.x,
            7 => 2.0 * v.y,
            _ => 2.0 * v.z,
        }
    });
    let svd = d.clone().svd(true, true);
    let cond = svd.singular_values.max() / svd.singular_values.min();
    if !(cond.is_finite() && cond <= MAX_ELLIPSOID_CONDITION) {
        return Err(MagError::IllConditioned(format!(
            "ellipsoid fit: the readings cover too little of the ellipsoid to tell hard from soft iron (design \
             condition number {cond:.3e}, limit {MAX_ELLIPSOID_CONDITION:.0e}); they vary least along {}: turn \
             the unit through more directions, or use the table-referenced fit",
            fmt_dir(&dirs.column(0).into_owned())
        )));
    }
    let u = svd
        .solve(&DVector::from_element(x.len(), 1.0), 0.0)
        .map_err(|e| MagError::IllConditioned(format!("ellipsoid fit: {e}")))?;
    let m = Matrix3::new(u[0], u[3], u[4], u[3], u[1], u[5], u[4], u[5], u[2]);
    let p = Vector3::new(u[6], u[7], u[8]);
    let eig_m = m.symmetric_eigen().eigenvalues;
    let not_ellipsoid = || MagError::NotEllipsoid {
        eigenvalues: [eig_m[0], eig_m[1], eig_m[2]],
    };
    if !(eig_m.min() > 0.0 || eig_m.max() < 0.0) {
        return Err(not_ellipsoid());
    }
    let m_inv = m.try_inverse().ok_or_else(not_ellipsoid)?;
    let bx = -(m_inv * p);
    // xᵀMx + 2pᵀx − 1 = (x − b)ᵀ M (x − b) − (1 + bᵀMb).
    let q = m / (1.0 + bx.dot(&(m * bx)));
    let eig_q = q.symmetric_eigen();
    if eig_q.eigenvalues.min() <= 0.0 {
        return Err(not_ellipsoid());
    }
    let b = mean + bx * scale;
    // In reading units: (m − b)ᵀ (Q/scale²) (m − b) = 1, so (Q/scale²)^−½ = scale · Q^−½ maps the unit sphere
    // onto the ellipsoid.
    let q_inv_sqrt = eig_q.eigenvectors
        * Matrix3::from_diagonal(&eig_q.eigenvalues.map(|l| 1.0 / l.sqrt()))
        * eig_q.eigenvectors.transpose()
        * scale;
    let (field, source) = match field_ut {
        Some(f) => (f, "given"),
        None => (
            pts.iter().map(|p| (p - b).norm()).sum::<f64>() / pts.len() as f64,
            "mean-norm",
        ),
    };
    let s = q_inv_sqrt / field;
    let s = (s + s.transpose()) * 0.5;
    let calibration = MagCalibration::from_parts(&b, &s, &Rotation3::identity());
    let res: Vec<f64> = pts.iter().map(|p| calibration.compensate(p).norm() - field).collect();
    Ok(EllipsoidFit {
        calibration,
        field_ut: field,
        field_source: source,
        points: pts.len(),
        norm_residual_rms_ut: (res.iter().map(|r| r * r).sum::<f64>() / res.len() as f64).sqrt(),
        norm_residual_max_ut: res.iter().fold(0.0, |a, r| a.max(r.abs())),
        condition_number: cond,
    })
}

// ---------------------------------------------------------------------------------------------------------
// Table-referenced fit

/// One static step of the table-referenced fit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MagStep {
    /// The true field in the IMU frame at the step's attitude, µT ([`field_in_imu_ut`]).
    pub field_imu_ut: [f64; 3],
    /// The magnetometer's mean over the step's dwell, µT.
    pub mag_ut: [f64; 3],
    /// 1σ of that mean per axis, µT, when known (a noise model). Give it for every step or for none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma_ut: Option<[f64; 3]>,
    /// The number of samples averaged: the relative weight when σ is not given.
    pub samples: u64,
}

/// The true field in the IMU frame at a table attitude, µT: `R_LIᵀ · h_L`.
pub fn field_in_imu_ut(site: &Site, mount: &Mount, angles_deg: &AxisTriple) -> Vector3<f64> {
    frames::imu_in_level(site, mount, angles_deg).inverse() * site.magnetic.enu_ut()
}

/// The table-referenced fit's result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TableFit {
    /// b, S and C, with σ.
    pub calibration: MagCalibration,
    /// "given" (every step's σ) or "residuals" (each axis's residual variance, steps weighted by samples).
    pub sigma_source: &'static str,
    pub steps: usize,
    /// `m − (A h + b)` per step, µT.
    pub residuals_ut: Vec<[f64; 3]>,
    pub residual_rms_ut: [f64; 3],
    /// Per magnetometer axis, χ² of the residuals per degree of freedom under the given σ (near 1 when the σ
    /// and the model are honest; NaN with exactly 4 steps, which leave no degree of freedom); exactly 1 when σ
    /// comes from the residuals.
    pub chi2_per_dof: [f64; 3],
    /// Of the normalised design `[h/|h|, 1]`; refused above [`MAX_TABLE_CONDITION`].
    pub condition_number: f64,
    /// A = S·C and its 1σ, row-major, for reports.
    pub matrix: [[f64; 3]; 3],
    pub matrix_sigma: [[f64; 3]; 3],
}

/// Why a set of field directions cannot determine the fit, from the scatter of the h_I about their mean.
fn table_conditioning_message(h: &[Vector3<f64>], cond: f64) -> String {
    let (_, spread, dirs) = scatter(h);
    let big = spread[2].max(1e-300);
    let flat = (0..3).filter(|&k| spread[k] < MIN_SPREAD_RATIO * big).count();
    let tail = format!(
        "so the hard iron cannot be told apart from the soft iron and alignment along it (condition number \
         {cond:.3e}, limit {MAX_TABLE_CONDITION})"
    );
    match flat {
        0 | 1 => format!(
            "table fit: the attitudes span only a plane of field directions: the field in the IMU frame never \
             changes its component along {} (spread {:.3} µT against {:.3} µT), {tail}; all the attitudes turn \
             about one axis: add positions with that axis tilted (e.g. on its side, or with the inner and middle \
             axes at other angles)",
            fmt_dir(&dirs.column(0).into_owned()),
            spread[0],
            spread[2]
        ),
        2 => format!(
            "table fit: the field in the IMU frame only changes along {} (spread across it {:.3} µT), {tail}; add \
             positions about two more axes",
            fmt_dir(&dirs.column(2).into_owned()),
            spread[1]
        ),
        _ => format!(
            "table fit: every step sees the same field in the IMU frame, {tail}; add positions with the unit \
             turned about at least two axes"
        ),
    }
}

/// The table-referenced fit: b, S and C with σ from static steps whose attitude the table gives.
pub fn fit_table(steps: &[MagStep]) -> Result<TableFit, MagError> {
    const NEED: usize = 4;
    let n = steps.len();
    if n < NEED {
        return Err(MagError::TooFewPoints {
            what: "table fit: static steps (4 unknowns per magnetometer axis)",
            got: n,
            need: NEED,
        });
    }
    let given = steps.iter().filter(|s| s.sigma_ut.is_some()).count();
    if given != 0 && given != n {
        let i = steps.iter().position(|s| s.sigma_ut.is_none()).unwrap_or(0);
        return Err(MagError::BadInput {
            what: "table fit: step",
            index: i,
            message: format!("has no sigma_ut while {given} of the {n} steps have one: give it for all or none"),
        });
    }
    let given = given == n;
    if !given && n == NEED {
        return Err(MagError::TooFewPoints {
            what: "table fit without per-step σ: static steps (4 leave no residual to estimate the noise from)",
            got: n,
            need: NEED + 1,
        });
    }
    for (i, s) in steps.iter().enumerate() {
        let bad = |message: String| MagError::BadInput {
            what: "table fit: step",
            index: i,
            message,
        };
        if !s.field_imu_ut.iter().chain(&s.mag_ut).all(|v| v.is_finite()) {
            return Err(bad(format!(
                "field {:?} or reading {:?} is not finite",
                s.field_imu_ut, s.mag_ut
            )));
        }
        match s.sigma_ut {
            Some(sig) if !sig.iter().all(|v| v.is_finite() && *v > 0.0) => {
                return Err(bad(format!("sigma_ut {sig:?} must be positive")));
            }
            None if s.samples == 0 => return Err(bad("has 0 samples".into())),
            _ => {}
        }
    }
    let h: Vec<Vector3<f64>> = steps.iter().map(|s| Vector3::from(s.field_imu_ut)).collect();
    let f_ref = (h.iter().map(|v| v.norm_squared()).sum::<f64>() / n as f64).sqrt();
    if f_ref <= 0.0 {
        return Err(MagError::BadInput {
            what: "table fit: step",
            index: 0,
            message: "every field is zero: the site's field intensity is missing".into(),
        });
    }
    let design = DMatrix::from_fn(n, 4, |r, c| if c < 3 { h[r][c] / f_ref } else { 1.0 });
    let sv = design.clone().svd(false, false).singular_values;
    let cond = sv.max() / sv.min();
    if !(cond.is_finite() && cond <= MAX_TABLE_CONDITION) {
        return Err(MagError::IllConditioned(table_conditioning_message(&h, cond)));
    }

    // One weighted LS per magnetometer axis j: m_j = a_jᵀ h + b_j, in unscaled units.
    let x = DMatrix::from_fn(n, 4, |r, c| if c < 3 { h[r][c] } else { 1.0 });
    let mut a = Matrix3::zeros();
    let mut b = Vector3::zeros();
    let mut cov_a = DMatrix::<f64>::zeros(9, 9);
    let mut sigma_b = [0.0; 3];
    let mut residuals = vec![[0.0; 3]; n];
    let mut rms = [0.0; 3];
    let mut chi2 = [1.0; 3];
    for j in 0..3 {
        let w: Vec<f64> = steps
            .iter()
            .map(|s| match s.sigma_ut {
                Some(sig) => 1.0 / (sig[j] * sig[j]),
                None => s.samples as f64,
            })
            .collect();
        let sw = DVector::from_iterator(n, w.iter().map(|v| v.sqrt()));
        let xw = DMatrix::from_fn(n, 4, |r, c| x[(r, c)] * sw[r]);
        let yw = DVector::from_fn(n, |r, _| steps[r].mag_ut[j] * sw[r]);
        let svd = xw.svd(true, true);
        let theta = svd
            .solve(&yw, 0.0)
            .map_err(|e| MagError::IllConditioned(format!("table fit: {e}")))?;
        // (XᵀWX)⁻¹ = V Σ⁻² Vᵀ.
        let v_t = svd.v_t.as_ref().expect("computed");
        let inv_s2 = DMatrix::from_diagonal(&svd.singular_values.map(|s| 1.0 / (s * s)));
        let mut cov = v_t.transpose() * inv_s2 * v_t;
        let mut wss = 0.0;
        let mut ss = 0.0;
        for r in 0..n {
            let pred = (0..4).map(|c| x[(r, c)] * theta[c]).sum::<f64>();
            let e = steps[r].mag_ut[j] - pred;
            residuals[r][j] = e;
            wss += w[r] * e * e;
            ss += e * e;
        }
        rms[j] = (ss / n as f64).sqrt();
        let dof = (n - 4) as f64;
        if given {
            chi2[j] = if dof > 0.0 { wss / dof } else { f64::NAN };
        } else {
            cov *= wss / dof;
        }
        for c in 0..3 {
            a[(j, c)] = theta[c];
        }
        b[j] = theta[3];
        sigma_b[j] = cov[(3, 3)].max(0.0).sqrt();
        for c in 0..3 {
            for c2 in 0..3 {
                cov_a[(3 * j + c, 3 * j + c2)] = cov[(c, c2)];
            }
        }
    }

    let (s, c) = polar_decomposition(&a)?;
    let mut calibration = MagCalibration::from_parts(&b, &s, &c);
    // σ of S and of the rotation vector: J cov_A Jᵀ with J the central-difference Jacobian of A ↦ (S, φ).
    let outputs = |a: &Matrix3<f64>| -> Result<DVector<f64>, MagError> {
        let (s, c) = polar_decomposition(a)?;
        let phi = c.scaled_axis() * 1e3;
        Ok(DVector::from_iterator(
            12,
            s.transpose().iter().copied().chain(phi.iter().copied()),
        ))
    };
    let step = 1e-6 * a.abs().max();
    let mut jac = DMatrix::<f64>::zeros(12, 9);
    for k in 0..9 {
        let (r, col) = (k / 3, k % 3);
        let mut plus = a;
        plus[(r, col)] += step;
        let mut minus = a;
        minus[(r, col)] -= step;
        let d = (outputs(&plus)? - outputs(&minus)?) / (2.0 * step);
        jac.set_column(k, &d);
    }
    let cov_out = &jac * cov_a.clone() * jac.transpose();
    let sd = |k: usize| cov_out[(k, k)].max(0.0).sqrt();
    calibration.sigma = Some(MagSigma {
        hard_iron_ut: sigma_b,
        soft_iron: [0, 1, 2].map(|i| [sd(3 * i), sd(3 * i + 1), sd(3 * i + 2)]),
        alignment_mrad: [sd(9), sd(10), sd(11)],
    });
    Ok(TableFit {
        calibration,
        sigma_source: if given { "given" } else { "residuals" },
        steps: n,
        residuals_ut: residuals,
        residual_rms_ut: rms,
        chi2_per_dof: chi2,
        condition_number: cond,
        matrix: [0, 1, 2].map(|i| [a[(i, 0)], a[(i, 1)], a[(i, 2)]]),
        matrix_sigma: [0, 1, 2].map(|i| [0, 1, 2].map(|c| cov_a[(3 * i + c, 3 * i + c)].max(0.0).sqrt())),
    })
}

// ---------------------------------------------------------------------------------------------------------
// Heading

/// Wraps to [0, 360).
fn wrap_360(a: f64) -> f64 {
    let w = a.rem_euclid(360.0);
    if w >= 360.0 {
        0.0
    } else {
        w
    }
}

/// Tilt-compensated true heading of the IMU x axis, degrees clockwise from true North in [0, 360), from the
/// compensated field and the specific force (any unit; at rest it points up), both in the IMU frame, and the
/// site's declination (east positive).
pub fn heading_deg(field_imu: &Vector3<f64>, accel_imu: &Vector3<f64>, declination_deg: f64) -> Result<f64, MagError> {
    if !(field_imu.iter().chain(accel_imu.iter()).all(|v| v.is_finite()) && declination_deg.is_finite()) {
        return Err(MagError::HeadingUndefined(format!(
            "field {field_imu:?}, specific force {accel_imu:?} or declination {declination_deg} is not finite"
        )));
    }
    let f = accel_imu.norm();
    if f <= 0.0 {
        return Err(MagError::HeadingUndefined(
            "the specific force is zero: up is unknown".into(),
        ));
    }
    let up = accel_imu / f;
    let h_h = field_imu - up * field_imu.dot(&up);
    if h_h.norm() < MIN_HORIZONTAL * field_imu.norm() || h_h.norm() == 0.0 {
        return Err(MagError::HeadingUndefined(
            "the field is vertical (or zero): no magnetic North (at a magnetic pole?)".into(),
        ));
    }
    let north = h_h.normalize();
    let east = north.cross(&up);
    let x = Vector3::x();
    let x_h = x - up * up.x;
    if x_h.norm() < MIN_HORIZONTAL {
        return Err(MagError::HeadingUndefined(
            "the IMU x axis is vertical: it has no heading".into(),
        ));
    }
    Ok(wrap_360(
        x.dot(&east).atan2(x.dot(&north)).to_degrees() + declination_deg,
    ))
}

/// The true heading of the IMU x axis from its attitude R_LI, degrees clockwise from true North in [0, 360).
pub fn true_heading_deg(r_li: &Rotation3<f64>) -> Result<f64, MagError> {
    let x = r_li * Vector3::x();
    if x.xy().norm() < MIN_HORIZONTAL {
        return Err(MagError::HeadingUndefined(
            "the IMU x axis is vertical: it has no heading".into(),
        ));
    }
    Ok(wrap_360(x.x.atan2(x.y).to_degrees()))
}

/// One attitude of a heading sweep: the table angles (the truth) and what the IMU read there.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepPoint {
    pub angles_deg: AxisTriple,
    /// Raw magnetometer reading (or step mean), µT.
    pub mag_ut: [f64; 3],
    /// The accelerometer, compensated by its own calibration, g, IMU frame.
    pub accel_g: [f64; 3],
}

/// The heading error a calibration leaves over a sweep.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HeadingError {
    pub points: usize,
    /// The largest |measured − true|, degrees.
    pub max_abs_deg: f64,
    pub rms_deg: f64,
    /// The mean (signed) error: a constant part, e.g. of a misalignment about the vertical.
    pub mean_deg: f64,
    /// Per point, measured − true wrapped to (−180, 180], degrees.
    pub errors_deg: Vec<f64>,
}

/// The heading error of `calibration` over `points`: measured heading (compensated field, accelerometer,
/// declination of the site) less the true heading of the IMU x axis from the table angles.
pub fn heading_sweep_error(
    calibration: &MagCalibration,
    site: &Site,
    mount: &Mount,
    points: &[SweepPoint],
) -> Result<HeadingError, MagError> {
    calibration.validate()?;
    if points.is_empty() {
        return Err(MagError::TooFewPoints {
            what: "heading sweep: points",
            got: 0,
            need: 1,
        });
    }
    let mut errors = Vec::with_capacity(points.len());
    for (i, p) in points.iter().enumerate() {
        let at = |e: MagError| MagError::BadInput {
            what: "heading sweep: point",
            index: i,
            message: format!("at angles {:?}: {e}", p.angles_deg),
        };
        let truth = true_heading_deg(&frames::imu_in_level(site, mount, &p.angles_deg)).map_err(at)?;
        let h = calibration.compensate(&Vector3::from(p.mag_ut));
        let measured = heading_deg(&h, &Vector3::from(p.accel_g), site.magnetic.declination_deg).map_err(at)?;
        errors.push(frames::wrap_deg(measured - truth));
    }
    let n = errors.len() as f64;
    Ok(HeadingError {
        points: errors.len(),
        max_abs_deg: errors.iter().fold(0.0, |a: f64, e| a.max(e.abs())),
        rms_deg: (errors.iter().map(|e| e * e).sum::<f64>() / n).sqrt(),
        mean_deg: errors.iter().sum::<f64>() / n,
        errors_deg: errors,
    })
}

/// The attitudes of a 360° outer-axis sweep at fixed inner and middle angles, `count` equal steps.
pub fn outer_sweep(inner_deg: f64, middle_deg: f64, count: usize) -> Vec<AxisTriple> {
    (0..count)
        .map(|k| [inner_deg, middle_deg, 360.0 * k as f64 / count as f64])
        .collect()
}

// ---------------------------------------------------------------------------------------------------------
// CSV

/// The columns [`read_mag_csv`] needs.
pub const CSV_COLUMNS: [&str; 3] = ["mx_ut", "my_ut", "mz_ut"];

/// Magnetometer readings from CSV text with a header naming `mx_ut,my_ut,mz_ut` (in any order; other
/// columns are ignored; blank lines are skipped). Errors name the line (1 = the header).
pub fn read_mag_csv(text: &str) -> Result<Vec<[f64; 3]>, MagError> {
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let Some((hl, header)) = lines.next() else {
        return Err(MagError::Csv {
            line: 1,
            message: format!("empty: expected a header with {}", CSV_COLUMNS.join(",")),
        });
    };
    let names: Vec<&str> = header.split(',').map(|s| s.trim().trim_matches('"')).collect();
    let mut idx = [0usize; 3];
    for (k, col) in CSV_COLUMNS.iter().enumerate() {
        idx[k] = names.iter().position(|n| n == col).ok_or_else(|| MagError::Csv {
            line: hl + 1,
            message: format!(
                "the header '{}' has no column {col} (needs {}; is the header missing?)",
                header.trim(),
                CSV_COLUMNS.join(",")
            ),
        })?;
    }
    let mut out = Vec::new();
    for (i, line) in lines {
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != names.len() {
            return Err(MagError::Csv {
                line: i + 1,
                message: format!("{} fields, the header has {}", fields.len(), names.len()),
            });
        }
        let mut p = [0.0; 3];
        for k in 0..3 {
            let s = fields[idx[k]];
            p[k] = s
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| MagError::Csv {
                    line: i + 1,
                    message: format!("{} = '{s}' is not a finite number", CSV_COLUMNS[k]),
                })?;
        }
        out.push(p);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// The simulated magnetometer's truth, applied directly (not through MagCalibration).
    struct Truth {
        b: Vector3<f64>,
        s: Matrix3<f64>,
        c: Rotation3<f64>,
    }

    impl Truth {
        fn with_alignment_mrad(phi: [f64; 3]) -> Truth {
            Truth {
                b: Vector3::new(12.0, -7.5, 25.0),
                s: Matrix3::new(1.08, 0.03, -0.02, 0.03, 0.95, 0.015, -0.02, 0.015, 1.02),
                c: Rotation3::from_scaled_axis(Vector3::from(phi) * 1e-3),
            }
        }
        fn read(&self, h: &Vector3<f64>) -> Vector3<f64> {
            self.s * (self.c * h) + self.b
        }
    }

    const PHI_MRAD: [f64; 3] = [8.0, -5.0, 12.0];
    /// σ of a step mean: 0.3 µT per sample over 100 samples.
    const SIGMA_MEAN_UT: f64 = 0.03;

    fn site() -> Site {
        Site {
            heading_deg: 30.0,
            ..Site::default()
        }
    }

    /// The 24 attitudes of the cube: each IMU axis up in turn, at four outer angles.
    fn cube_attitudes() -> Vec<AxisTriple> {
        let ups = [
            Vector3::x(),
            -Vector3::x(),
            Vector3::y(),
            -Vector3::y(),
            Vector3::z(),
            -Vector3::z(),
        ];
        ups.iter()
            .flat_map(|u| {
                [0.0, 90.0, 180.0, 270.0].map(|outer| {
                    let mut a = frames::angles_pointing_up(&Mount::default(), u);
                    a[2] = outer;
                    a
                })
            })
            .collect()
    }

    /// 24 tilted attitudes between the cube's.
    fn tilted_grid() -> Vec<AxisTriple> {
        let mut out = Vec::new();
        for inner in [30.0, 150.0, 270.0] {
            for middle in [-50.0, 20.0] {
                for outer in [45.0, 135.0, 225.0, 315.0] {
                    out.push([inner, middle, outer]);
                }
            }
        }
        out
    }

    fn noisy(rng: &mut ChaCha8Rng, v: Vector3<f64>, sigma: f64) -> [f64; 3] {
        let n = Normal::new(0.0, sigma).unwrap();
        [v.x + n.sample(rng), v.y + n.sample(rng), v.z + n.sample(rng)]
    }

    fn steps(t: &Truth, attitudes: &[AxisTriple], rng: &mut ChaCha8Rng, give_sigma: bool) -> Vec<MagStep> {
        attitudes
            .iter()
            .map(|a| {
                let h = field_in_imu_ut(&site(), &Mount::default(), a);
                MagStep {
                    field_imu_ut: h.into(),
                    mag_ut: noisy(rng, t.read(&h), SIGMA_MEAN_UT),
                    sigma_ut: give_sigma.then_some([SIGMA_MEAN_UT; 3]),
                    samples: 100,
                }
            })
            .collect()
    }

    fn sweep(t: &Truth, rng: &mut ChaCha8Rng) -> Vec<SweepPoint> {
        let mut pts = Vec::new();
        for (inner, middle) in [(0.0, 0.0), (20.0, -10.0)] {
            for a in outer_sweep(inner, middle, 36) {
                let i = frames::imu_inputs(&site(), &Mount::default(), &a, &[0.0; 3]);
                let h = field_in_imu_ut(&site(), &Mount::default(), &a);
                pts.push(SweepPoint {
                    angles_deg: a,
                    mag_ut: noisy(rng, t.read(&h), SIGMA_MEAN_UT),
                    accel_g: noisy(rng, i.specific_force_g, 1e-4),
                });
            }
        }
        pts
    }

    /// (parameter errors over their σ) for b, the six distinct S entries, and φ.
    fn normalised_errors(fit: &MagCalibration, t: &Truth) -> [Vec<f64>; 3] {
        let sig = fit.sigma.expect("table fit has σ");
        let b = (0..3)
            .map(|k| (fit.hard_iron_ut[k] - t.b[k]) / sig.hard_iron_ut[k])
            .collect();
        let s = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]
            .iter()
            .map(|&(i, j)| (fit.soft_iron[i][j] - t.s[(i, j)]) / sig.soft_iron[i][j])
            .collect();
        let phi_true = t.c.scaled_axis() * 1e3;
        let phi = (0..3)
            .map(|k| (fit.alignment_mrad[k] - phi_true[k]) / sig.alignment_mrad[k])
            .collect();
        [b, s, phi]
    }

    #[test]
    fn polar_decomposition_splits_a_into_the_soft_iron_and_the_rotation() {
        let t = Truth::with_alignment_mrad([30.0, -20.0, 50.0]);
        let (s, c) = polar_decomposition(&(t.s * t.c.matrix())).unwrap();
        assert!((s - t.s).abs().max() < 1e-12, "{s}");
        assert!((c.scaled_axis() - t.c.scaled_axis()).norm() < 1e-12);
        let flipped = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0)) * t.s;
        assert!(matches!(
            polar_decomposition(&flipped),
            Err(MagError::Reflection { .. })
        ));
    }

    #[test]
    fn compensate_inverts_the_model_and_the_json_has_its_shape() {
        let t = Truth::with_alignment_mrad(PHI_MRAD);
        let cal = MagCalibration::from_parts(&t.b, &t.s, &t.c);
        for a in cube_attitudes() {
            let h = field_in_imu_ut(&site(), &Mount::default(), &a);
            assert!((cal.compensate(&t.read(&h)) - h).norm() < 1e-10);
        }
        let v = serde_json::to_value(cal).unwrap();
        assert_eq!(v["hard_iron_ut"][2], 25.0);
        assert_eq!(v["soft_iron"][0][1], 0.03);
        assert!((v["alignment_mrad"][2].as_f64().unwrap() - 12.0).abs() < 1e-9);
        assert!(v.get("sigma").is_none());
        let back: MagCalibration = serde_json::from_value(v).unwrap();
        assert_eq!(back, cal);
        let mut bad = cal;
        bad.soft_iron[0][1] = 0.5;
        assert!(bad.validate().unwrap_err().to_string().contains("not symmetric"));
    }

    #[test]
    fn table_fit_recovers_hard_iron_soft_iron_and_alignment_within_3_sigma() {
        let t = Truth::with_alignment_mrad(PHI_MRAD);
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let fit = fit_table(&steps(&t, &cube_attitudes(), &mut rng, false)).unwrap();
        assert_eq!(fit.sigma_source, "residuals");
        let sig = fit.calibration.sigma.unwrap();
        println!("b {:?} ± {:?}", fit.calibration.hard_iron_ut, sig.hard_iron_ut);
        println!("φ {:?} ± {:?} mrad", fit.calibration.alignment_mrad, sig.alignment_mrad);
        println!("S σ {:?}; condition {:.2}", sig.soft_iron, fit.condition_number);
        for group in normalised_errors(&fit.calibration, &t) {
            for z in group {
                assert!(z.abs() < 3.0, "{z}");
            }
        }
        // σ is of the size the noise predicts: b ≈ 0.03/√(24/3)... well under 0.05 µT, φ well under 1 mrad.
        assert!(sig.hard_iron_ut.iter().all(|s| *s > 0.001 && *s < 0.05), "{sig:?}");
        assert!(sig.alignment_mrad.iter().all(|s| *s > 0.01 && *s < 1.0), "{sig:?}");
        assert!(fit.condition_number < 5.0);
    }

    #[test]
    fn table_fit_sigma_is_honest_over_many_seeds() {
        let t = Truth::with_alignment_mrad(PHI_MRAD);
        for give_sigma in [false, true] {
            let mut all: [Vec<f64>; 3] = Default::default();
            let mut chi2 = Vec::new();
            for seed in 0..300 {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let fit = fit_table(&steps(&t, &cube_attitudes(), &mut rng, give_sigma)).unwrap();
                for (acc, z) in all.iter_mut().zip(normalised_errors(&fit.calibration, &t)) {
                    acc.extend(z);
                }
                chi2.extend(fit.chi2_per_dof);
            }
            for (name, z) in ["hard iron", "soft iron", "alignment"].iter().zip(&all) {
                let rms = (z.iter().map(|v| v * v).sum::<f64>() / z.len() as f64).sqrt();
                println!(
                    "σ from {}: {name}: RMS of error/σ {rms:.3} over {}",
                    give_sigma,
                    z.len()
                );
                assert!((0.85..1.15).contains(&rms), "{name} {give_sigma}: {rms}");
            }
            let mean_chi2 = chi2.iter().sum::<f64>() / chi2.len() as f64;
            assert!((0.9..1.1).contains(&mean_chi2), "{mean_chi2}");
        }
    }

    #[test]
    fn ellipsoid_fit_recovers_hard_and_soft_iron_but_not_the_alignment() {
        let t = Truth::with_alignment_mrad(PHI_MRAD);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut att = cube_attitudes();
        att.extend(tilted_grid());
        let data = steps(&t, &att, &mut rng, false);
        let pts: Vec<[f64; 3]> = data.iter().map(|s| s.mag_ut).collect();
        let f = site().magnetic.intensity_ut;
        let fit = fit_ellipsoid(&pts, Some(f)).unwrap();
        let cal = fit.calibration;
        println!(
            "ellipsoid: b {:?}, norm residual RMS {:.4} µT, condition {:.1}",
            cal.hard_iron_ut, fit.norm_residual_rms_ut, fit.condition_number
        );
        assert!((cal.hard_iron() - t.b).norm() < 0.05, "{:?}", cal.hard_iron_ut);
        assert!((cal.soft_iron_matrix() - t.s).abs().max() < 1e-3, "{:?}", cal.soft_iron);
        assert_eq!(cal.alignment_mrad, [0.0; 3]);
        assert!(fit.norm_residual_rms_ut < 2.0 * SIGMA_MEAN_UT && fit.norm_residual_rms_ut > 0.3 * SIGMA_MEAN_UT);
        // What it compensates to is the field turned by C: the alignment is left in.
        let mut worst_vs_c = 0.0f64;
        let mut worst_vs_h = 0.0f64;
        for s in &data {
            let h = Vector3::from(s.field_imu_ut);
            let got = cal.compensate(&Vector3::from(s.mag_ut));
            worst_vs_c = worst_vs_c.max((got - t.c * h).norm() / f);
            worst_vs_h = worst_vs_h.max((got - h).norm() / f);
        }
        assert!(worst_vs_c < 3e-3 && worst_vs_h > 10e-3, "{worst_vs_c} {worst_vs_h}");
        // Without the intensity, S is scaled to the mean norm: the same up to that factor.
        let free = fit_ellipsoid(&pts, None).unwrap();
        assert_eq!(free.field_source, "mean-norm");
        let k = free.field_ut / f;
        assert!((free.calibration.soft_iron_matrix() * k - t.s).abs().max() < 1e-3);
        assert!((free.calibration.hard_iron() - t.b).norm() < 0.05);
    }

    #[test]
    fn heading_is_that_of_the_imu_x_axis_clockwise_from_true_north() {
        let s = site();
        let mount = Mount {
            rpy_deg: [5.0, -3.0, 20.0],
        };
        // Level, all angles zero: the IMU x axis is the base x, at the site heading (30°); a positive outer
        // angle turns counter-clockwise seen from above, so outer 100° heads 30 − 100 = −70 = 290°.
        let level = Mount::default();
        let h = field_in_imu_ut(&s, &level, &[0.0; 3]);
        let f = frames::imu_inputs(&s, &level, &[0.0; 3], &[0.0; 3]).specific_force_g;
        assert!((heading_deg(&h, &f, s.magnetic.declination_deg).unwrap() - 30.0).abs() < 1e-9);
        let h = field_in_imu_ut(&s, &level, &[0.0, 0.0, 100.0]);
        assert!((heading_deg(&h, &f, s.magnetic.declination_deg).unwrap() - 290.0).abs() < 1e-9);
        // Tilted, against the attitude itself.
        for inner in [-40.0, 0.0, 25.0, 170.0] {
            for middle in [-60.0, 0.0, 35.0] {
                for outer in [0.0, 77.0, 200.0, 333.0] {
                    let a = [inner, middle, outer];
                    let truth = true_heading_deg(&frames::imu_in_level(&s, &mount, &a)).unwrap();
                    let h = field_in_imu_ut(&s, &mount, &a);
                    let f = frames::imu_inputs(&s, &mount, &a, &[0.0; 3]).specific_force_g;
                    let got = heading_deg(&h, &f, s.magnetic.declination_deg).unwrap();
                    assert!(frames::wrap_deg(got - truth).abs() < 1e-9, "{a:?}: {got} vs {truth}");
                }
            }
        }
        // x straight up: no heading.
        let a = frames::angles_pointing_up(&Mount::default(), &Vector3::x());
        let h = field_in_imu_ut(&s, &Mount::default(), &a);
        let f = frames::imu_inputs(&s, &Mount::default(), &a, &[0.0; 3]).specific_force_g;
        assert!(matches!(heading_deg(&h, &f, 6.0), Err(MagError::HeadingUndefined(_))));
    }

    #[test]
    fn a_yaw_misalignment_is_a_constant_heading_error_of_its_size() {
        // m = Rz(10 mrad) h, uncompensated, level: magnetic North appears turned counter-clockwise by 10 mrad,
        // so every heading reads 0.573° more.
        let t = Truth {
            b: Vector3::zeros(),
            s: Matrix3::identity(),
            c: Rotation3::from_scaled_axis(Vector3::new(0.0, 0.0, 0.010)),
        };
        let pts: Vec<SweepPoint> = outer_sweep(0.0, 0.0, 24)
            .into_iter()
            .map(|a| SweepPoint {
                angles_deg: a,
                mag_ut: t.read(&field_in_imu_ut(&site(), &Mount::default(), &a)).into(),
                accel_g: [0.0, 0.0, 1.0],
            })
            .collect();
        let e = heading_sweep_error(&MagCalibration::identity(), &site(), &Mount::default(), &pts).unwrap();
        for err in &e.errors_deg {
            assert!((err - 0.010f64.to_degrees()).abs() < 1e-9, "{err}");
        }
        assert!((e.max_abs_deg - 0.5729578).abs() < 1e-6 && (e.rms_deg - e.max_abs_deg).abs() < 1e-9);
    }

    /// Both fits on the same calibration data, then the same sweep: (table, ellipsoid, predicted by C alone).
    fn heading_errors(phi: [f64; 3], seed: u64) -> (HeadingError, HeadingError, f64) {
        let t = Truth::with_alignment_mrad(phi);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut att = cube_attitudes();
        att.extend(tilted_grid());
        let data = steps(&t, &att, &mut rng, false);
        let table = fit_table(&data).unwrap().calibration;
        let pts: Vec<[f64; 3]> = data.iter().map(|s| s.mag_ut).collect();
        let ell = fit_ellipsoid(&pts, Some(site().magnetic.intensity_ut))
            .unwrap()
            .calibration;
        let sw = sweep(&t, &mut rng);
        let e_table = heading_sweep_error(&table, &site(), &Mount::default(), &sw).unwrap();
        let e_ell = heading_sweep_error(&ell, &site(), &Mount::default(), &sw).unwrap();
        // What C alone does to the heading: the exact field turned by C, exact up.
        let predicted = sw
            .iter()
            .map(|p| {
                let h = field_in_imu_ut(&site(), &Mount::default(), &p.angles_deg);
                let r = frames::imu_in_level(&site(), &Mount::default(), &p.angles_deg);
                let up = r.inverse() * Vector3::z();
                let got = heading_deg(&(t.c * h), &up, site().magnetic.declination_deg).unwrap();
                frames::wrap_deg(got - true_heading_deg(&r).unwrap()).abs()
            })
            .fold(0.0, f64::max);
        (e_table, e_ell, predicted)
    }

    #[test]
    fn table_fit_leaves_less_heading_error_than_the_ellipsoid_fit_which_keeps_the_misalignment() {
        let (table, ell, predicted) = heading_errors(PHI_MRAD, 11);
        println!(
            "misaligned {PHI_MRAD:?} mrad: heading error max/RMS: table fit {:.3}°/{:.3}°, ellipsoid fit \
             {:.3}°/{:.3}°, the misalignment alone {predicted:.3}°",
            table.max_abs_deg, table.rms_deg, ell.max_abs_deg, ell.rms_deg
        );
        assert!(table.max_abs_deg < 0.3 * ell.max_abs_deg);
        assert!(
            (ell.max_abs_deg - predicted).abs() < 0.1 + 0.1 * predicted,
            "{} {predicted}",
            ell.max_abs_deg
        );
        assert!(predicted > 0.8);
        let (table0, ell0, predicted0) = heading_errors([0.0; 3], 11);
        println!(
            "aligned: heading error max/RMS: table fit {:.3}°/{:.3}°, ellipsoid fit {:.3}°/{:.3}°",
            table0.max_abs_deg, table0.rms_deg, ell0.max_abs_deg, ell0.rms_deg
        );
        assert!(predicted0 < 1e-9, "{predicted0}");
        assert!(ell0.max_abs_deg < 2.0 * table0.max_abs_deg + 0.05 && ell0.max_abs_deg < 0.3);
        assert!(ell0.max_abs_deg < 0.3 * ell.max_abs_deg);
    }

    #[test]
    fn attitudes_about_one_axis_are_refused_naming_the_missing_direction() {
        let t = Truth::with_alignment_mrad(PHI_MRAD);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        // Outer axis only, level: the outer axis is IMU z; inner axis only: IMU x.
        for (att, axis) in [
            (outer_sweep(0.0, 0.0, 12), "the z axis"),
            ((0..12).map(|k| [30.0 * k as f64, 0.0, 40.0]).collect(), "the x axis"),
        ] {
            let e = fit_table(&steps(&t, &att, &mut rng, false)).unwrap_err().to_string();
            assert!(
                e.contains("only a plane") && e.contains(axis) && e.contains("tilted"),
                "{e}"
            );
        }
        let e = fit_table(&steps(&t, &cube_attitudes()[..3], &mut rng, true)).unwrap_err();
        assert!(matches!(e, MagError::TooFewPoints { got: 3, need: 4, .. }), "{e}");
        let one: Vec<AxisTriple> = vec![[0.0; 3]; 6];
        let e = fit_table(&steps(&t, &one, &mut rng, false)).unwrap_err().to_string();
        assert!(e.contains("the same field"), "{e}");
        // The ellipsoid fit: a level turn puts the readings on a plane (here an ideal magnetometer's: along z).
        let ideal = Truth {
            b: Vector3::new(5.0, 5.0, 5.0),
            s: Matrix3::identity(),
            c: Rotation3::identity(),
        };
        let pts: Vec<[f64; 3]> = steps(&ideal, &outer_sweep(0.0, 0.0, 36), &mut rng, false)
            .iter()
            .map(|s| s.mag_ut)
            .collect();
        let e = fit_ellipsoid(&pts, None).unwrap_err().to_string();
        assert!(e.contains("on a plane") && e.contains("the z axis"), "{e}");
        let e = fit_ellipsoid(&pts[..5], None).unwrap_err();
        assert!(matches!(e, MagError::TooFewPoints { got: 5, need: 9, .. }), "{e}");
    }

    #[test]
    fn a_surface_that_is_not_an_ellipsoid_is_refused() {
        // Points on the hyperboloid x² + y² − z² = 400.
        let mut pts = Vec::new();
        for i in 0..12 {
            for k in -3..=3 {
                let (th, u) = (i as f64 * 30f64.to_radians(), k as f64 * 0.3);
                pts.push([20.0 * u.cosh() * th.cos(), 20.0 * u.cosh() * th.sin(), 20.0 * u.sinh()]);
            }
        }
        let e = fit_ellipsoid(&pts, None).unwrap_err();
        assert!(matches!(e, MagError::NotEllipsoid { .. }), "{e}");
        assert!(e.to_string().contains("not an ellipsoid"));
        let mut nan = pts.clone();
        nan[4][1] = f64::NAN;
        assert!(fit_ellipsoid(&nan, None).unwrap_err().to_string().contains("reading 4"));
    }

    #[test]
    fn readings_from_a_small_cap_are_refused() {
        // Within 20° of one direction: not a plane, but too little of the sphere to tell the centre.
        let mut pts = Vec::new();
        for polar in [5.0f64, 10.0, 15.0, 20.0] {
            for k in 0..12 {
                let az = (30.0 * k as f64).to_radians();
                let (s, c) = (polar.to_radians().sin(), polar.to_radians().cos());
                pts.push([48.0 * s * az.cos() + 10.0, 48.0 * s * az.sin(), 48.0 * c - 20.0]);
            }
        }
        pts.push([10.0, 0.0, 28.0]);
        let e = fit_ellipsoid(&pts, Some(48.0)).unwrap_err().to_string();
        assert!(e.contains("cover too little") && e.contains("condition number"), "{e}");
    }

    #[test]
    fn mixed_or_bad_step_sigma_is_refused() {
        let t = Truth::with_alignment_mrad(PHI_MRAD);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut s = steps(&t, &cube_attitudes(), &mut rng, true);
        s[5].sigma_ut = None;
        let e = fit_table(&s).unwrap_err().to_string();
        assert!(e.contains("step 5") && e.contains("all or none"), "{e}");
        s[5].sigma_ut = Some([0.0, 1.0, 1.0]);
        assert!(fit_table(&s).unwrap_err().to_string().contains("positive"));
    }

    #[test]
    fn csv_needs_the_header_and_names_the_bad_line() {
        let ok = "t_s,mz_ut,mx_ut,my_ut\n0.0,3,1,2\n\n0.1,-3.5,1e1,0\n";
        assert_eq!(read_mag_csv(ok).unwrap(), vec![[1.0, 2.0, 3.0], [10.0, 0.0, -3.5]]);
        let e = read_mag_csv("1,2,3\n4,5,6\n").unwrap_err().to_string();
        assert!(
            e.starts_with("line 1:") && e.contains("mx_ut") && e.contains("header"),
            "{e}"
        );
        let e = read_mag_csv("mx_ut,my_ut,mz_ut\n1,2,3\n1,x,3\n")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("line 3:") && e.contains("my_ut = 'x'"), "{e}");
        let e = read_mag_csv("mx_ut,my_ut,mz_ut\n1,2\n").unwrap_err().to_string();
        assert!(e.starts_with("line 2:") && e.contains("2 fields"), "{e}");
        assert!(read_mag_csv("").unwrap_err().to_string().contains("empty"));
    }
}
