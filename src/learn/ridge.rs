//! Ridge regression kept as sufficient statistics.
//!
//! DAgger's dataset only grows, and the policy is refit after every new batch of expert labels.
//! The ridge solution depends on the data only through ΦᵀΦ (d×d) and ΦᵀY (d×m), so keeping
//! those two sums instead of the samples makes a refit cost O(d³) whatever the number of
//! samples N, lets two shards of statistics be merged by addition, and makes the whole learner
//! state a few hundred kilobytes that can be persisted as bytes.

use std::borrow::Cow;

use nalgebra::{DMatrix, DMatrixView};

use super::LearnError;

/// First bytes of [`RidgeStats::to_bytes`].
const MAGIC: &[u8; 8] = b"APRRIDGE";
/// Layout version of [`RidgeStats::to_bytes`].
const VERSION: u32 = 1;
/// Magic (8) + version (4) + d (8) + m (8) + n (8).
const HEADER_LEN: usize = 8 + 4 + 8 + 8 + 8;

/// Checks that λ is a finite number above zero, so (ΦᵀΦ + λI) is positive definite.
pub(crate) fn check_lambda(lambda: f64) -> Result<(), LearnError> {
    if lambda.is_finite() && lambda > 0.0 {
        Ok(())
    } else {
        Err(LearnError::InvalidLambda(lambda))
    }
}

/// How many samples [`RidgeStats::add`] buffers before folding them into ΦᵀΦ with one matrix
/// product.
const BLOCK: usize = 128;

/// Width of the column panels in which a block is folded into the upper triangle of ΦᵀΦ.
const PANEL: usize = 64;

/// ΦᵀΦ and ΦᵀY accumulated over every labeled step seen so far, so a refit never reloads the dataset:
/// adding a sample costs O(d² + d·m), solving costs O(d³) regardless of N.
///
/// A sample's ΦᵀY part is added at once. Its ΦᵀΦ part, the expensive one, is buffered: every
/// 128 samples, the block P (d×128) is folded into the upper triangle as
/// ΦᵀΦ += P·diag(w)·Pᵀ with cache-blocked SIMD matrix products, which at d = 256 is about 2.5×
/// faster than 128 separate rank-1 updates (those are limited by memory traffic over the d×d
/// matrix): 10⁵ samples at d = 256 take about 0.4 s in release on one core. The Gram matrix is kept
/// exactly symmetric (the upper triangle is mirrored onto the lower after each block). Every
/// read, [`solve`](Self::solve), [`merge`](Self::merge), [`to_bytes`](Self::to_bytes) and `==`,
/// includes the buffered samples, so the buffer is invisible apart from speed.
#[derive(Debug, Clone)]
pub struct RidgeStats {
    /// d, the feature dimension.
    d: usize,
    /// m, the number of regression outputs.
    m: usize,
    /// Σ wᵢ φᵢ φᵢᵀ over the folded samples (d×d, symmetric).
    gram: DMatrix<f64>,
    /// Σ wᵢ φᵢ yᵢᵀ over all samples (d×m).
    cross: DMatrix<f64>,
    /// Number of samples added (each `add`/`add_weighted` call counts 1, whatever its weight).
    n: u64,
    /// Feature vectors not yet folded into `gram`, one after another (column-major d×k).
    pending: Vec<f64>,
    /// Their weights, k of them.
    pending_weights: Vec<f64>,
}

impl PartialEq for RidgeStats {
    /// Equal when the statistics are: same shapes, count, ΦᵀY and ΦᵀΦ (buffered samples
    /// included), however they are split between buffer and matrix.
    fn eq(&self, other: &Self) -> bool {
        self.d == other.d
            && self.m == other.m
            && self.n == other.n
            && self.cross == other.cross
            && *self.settled_gram() == *other.settled_gram()
    }
}

impl RidgeStats {
    /// Empty statistics for `feature_dim`-long feature vectors and `outputs`-long targets.
    pub fn new(feature_dim: usize, outputs: usize) -> Self {
        RidgeStats {
            d: feature_dim,
            m: outputs,
            gram: DMatrix::zeros(feature_dim, feature_dim),
            cross: DMatrix::zeros(feature_dim, outputs),
            n: 0,
            pending: Vec::new(),
            pending_weights: Vec::new(),
        }
    }

    /// d, the feature dimension these statistics accept.
    pub fn feature_dim(&self) -> usize {
        self.d
    }

    /// m, the number of outputs (targets per sample).
    pub fn outputs(&self) -> usize {
        self.m
    }

    /// Adds one labeled sample with weight 1: ΦᵀΦ += φφᵀ, ΦᵀY += φyᵀ.
    ///
    /// # Panics
    /// If `phi.len()` ≠ d or `y.len()` ≠ m. Non-finite values are not checked here (that would
    /// cost as much as the update); they surface as an error at [`solve`](Self::solve).
    pub fn add(&mut self, phi: &[f64], y: &[f64]) {
        self.add_weighted(phi, y, 1.0);
    }

    /// Adds one labeled sample with weight w: ΦᵀΦ += w·φφᵀ, ΦᵀY += w·φyᵀ.
    ///
    /// Weights let recent DAgger iterations or rare situations count more. A weight of 0 still
    /// counts toward [`count`](Self::count) but changes nothing else.
    ///
    /// # Panics
    /// If `phi.len()` ≠ d or `y.len()` ≠ m.
    pub fn add_weighted(&mut self, phi: &[f64], y: &[f64], weight: f64) {
        assert_eq!(phi.len(), self.d, "RidgeStats: feature vector length");
        assert_eq!(y.len(), self.m, "RidgeStats: target vector length");
        self.n = self.n.saturating_add(1);
        if weight == 0.0 {
            return;
        }
        let d = self.d;
        // Column-major: column k of ΦᵀY is cross[k*d .. (k+1)*d].
        let cross = self.cross.as_mut_slice();
        for (k, &yk) in y.iter().enumerate() {
            let a = weight * yk;
            if a == 0.0 {
                continue;
            }
            for (c, &pi) in cross[k * d..(k + 1) * d].iter_mut().zip(phi) {
                *c += a * pi;
            }
        }
        if self.pending.capacity() == 0 {
            self.pending.reserve_exact(d * BLOCK);
            self.pending_weights.reserve_exact(BLOCK);
        }
        self.pending.extend_from_slice(phi);
        self.pending_weights.push(weight);
        if self.pending_weights.len() == BLOCK {
            self.flush();
        }
    }

    /// Takes back a sample added before — an expert label that was overridden:
    /// ΦᵀΦ −= φφᵀ, ΦᵀY −= φyᵀ, and one sample fewer.
    ///
    /// # Panics
    /// If `phi.len()` ≠ d or `y.len()` ≠ m.
    pub fn remove(&mut self, phi: &[f64], y: &[f64]) {
        self.add_weighted(phi, y, -1.0);
        self.n = self.n.saturating_sub(2);
    }

    /// Folds the buffered samples into the Gram matrix: gram += P·diag(w)·Pᵀ, then mirrors the
    /// upper triangle onto the lower one so it stays exactly symmetric.
    fn flush(&mut self) {
        fold_block(&mut self.gram, &self.pending, &self.pending_weights);
        self.pending.clear();
        self.pending_weights.clear();
    }

    /// ΦᵀΦ including the buffered samples (borrowed when there are none).
    fn settled_gram(&self) -> Cow<'_, DMatrix<f64>> {
        if self.pending_weights.is_empty() {
            Cow::Borrowed(&self.gram)
        } else {
            let mut gram = self.gram.clone();
            fold_block(&mut gram, &self.pending, &self.pending_weights);
            Cow::Owned(gram)
        }
    }

    /// Adds another shard's statistics to these (sums add), e.g. to combine datasets gathered
    /// separately. Errors if the feature dimensions or output counts differ.
    pub fn merge(&mut self, other: &RidgeStats) -> Result<(), LearnError> {
        if other.d != self.d {
            return Err(LearnError::ShapeMismatch {
                what: "merged ridge statistics feature dimension",
                expected: self.d,
                found: other.d,
            });
        }
        if other.m != self.m {
            return Err(LearnError::ShapeMismatch {
                what: "merged ridge statistics output count",
                expected: self.m,
                found: other.m,
            });
        }
        self.flush();
        self.gram += &*other.settled_gram();
        self.cross += &other.cross;
        self.n = self.n.saturating_add(other.n);
        Ok(())
    }

    /// Number of samples added so far (merged shards included).
    pub fn count(&self) -> u64 {
        self.n
    }

    /// W = (ΦᵀΦ + λI)⁻¹ ΦᵀY, returned as an m×d matrix (one row per output) so that ŷ = W φ.
    ///
    /// Every feature is penalised, the bias column included. Solved by Cholesky factorisation of
    /// the symmetric matrix ΦᵀΦ + λI, which is positive definite for any λ > 0. With no samples
    /// the result is all zeros.
    ///
    /// Errors: λ ≤ 0 or not finite ([`LearnError::InvalidLambda`]); the factorisation fails
    /// ([`LearnError::NotPositiveDefinite`], only possible with non-finite or enormous
    /// statistics); the solution is not finite ([`LearnError::NonFinite`]).
    pub fn solve(&self, lambda: f64) -> Result<DMatrix<f64>, LearnError> {
        check_lambda(lambda)?;
        if !self.cross.iter().all(|v| v.is_finite()) {
            return Err(LearnError::NonFinite("ridge statistics ΦᵀY"));
        }
        let mut a = self.settled_gram().into_owned();
        for j in 0..self.d {
            a[(j, j)] += lambda;
        }
        if !a.iter().all(|v| v.is_finite()) {
            return Err(LearnError::NonFinite("ridge statistics ΦᵀΦ"));
        }
        let cholesky = a.cholesky().ok_or(LearnError::NotPositiveDefinite)?;
        let solution = cholesky.solve(&self.cross); // d×m
        if !solution.iter().all(|v| v.is_finite()) {
            return Err(LearnError::NonFinite("ridge solution"));
        }
        Ok(solution.transpose())
    }

    /// Serializes the statistics, exactly, for persistence.
    ///
    /// Layout, all little-endian:
    /// - bytes 0..8: magic `APRRIDGE`;
    /// - u32 version (= 1);
    /// - u64 d, u64 m, u64 n;
    /// - the Gram upper triangle (the matrix is symmetric), d(d+1)/2 f64, column by column (column j: rows 0..=j);
    /// - ΦᵀY, d·m f64, column by column (column k: rows 0..d).
    pub fn to_bytes(&self) -> Vec<u8> {
        let d = self.d;
        let values = d * (d + 1) / 2 + d * self.m;
        let mut out = Vec::with_capacity(HEADER_LEN + 8 * values);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&VERSION.to_le_bytes());
        out.extend_from_slice(&(d as u64).to_le_bytes());
        out.extend_from_slice(&(self.m as u64).to_le_bytes());
        out.extend_from_slice(&self.n.to_le_bytes());
        let settled = self.settled_gram();
        let gram = settled.as_slice();
        for j in 0..d {
            for g in &gram[j * d..j * d + j + 1] {
                out.extend_from_slice(&g.to_le_bytes());
            }
        }
        for c in self.cross.as_slice() {
            out.extend_from_slice(&c.to_le_bytes());
        }
        out
    }

    /// Reads statistics written by [`to_bytes`](Self::to_bytes) (the Gram matrix is mirrored
    /// back from its upper triangle); the result equals the original bit for bit. Errors on a wrong magic or version, and on any length other than exactly the
    /// one the header announces (truncated or trailing bytes).
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, LearnError> {
        if bytes.len() < HEADER_LEN {
            return Err(LearnError::MalformedBytes(format!(
                "{} bytes is shorter than the {HEADER_LEN}-byte header",
                bytes.len()
            )));
        }
        if &bytes[..8] != MAGIC {
            return Err(LearnError::MalformedBytes(
                "missing the APRRIDGE magic; not ridge statistics".into(),
            ));
        }
        let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4-byte slice"));
        if version != VERSION {
            return Err(LearnError::MalformedBytes(format!(
                "layout version {version}, only version {VERSION} is understood"
            )));
        }
        let read_u64 =
            |at: usize| u64::from_le_bytes(bytes[at..at + 8].try_into().expect("8-byte slice"));
        let (d64, m64, n) = (read_u64(12), read_u64(20), read_u64(28));
        let too_big = || {
            LearnError::MalformedBytes(format!("header sizes d = {d64}, m = {m64} are too large"))
        };
        let d = usize::try_from(d64).map_err(|_| too_big())?;
        let m = usize::try_from(m64).map_err(|_| too_big())?;
        let upper = d
            .checked_add(1)
            .and_then(|d1| d.checked_mul(d1))
            .map(|v| v / 2)
            .ok_or_else(too_big)?;
        let expected = d
            .checked_mul(m)
            .and_then(|dm| dm.checked_add(upper))
            .and_then(|v| v.checked_mul(8))
            .and_then(|v| v.checked_add(HEADER_LEN))
            .ok_or_else(too_big)?;
        if bytes.len() != expected {
            return Err(LearnError::MalformedBytes(format!(
                "{} bytes, but d = {d} and m = {m} need exactly {expected}",
                bytes.len()
            )));
        }
        let mut values = bytes[HEADER_LEN..]
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8-byte chunk")));
        let mut stats = RidgeStats::new(d, m);
        {
            let gram = stats.gram.as_mut_slice();
            for j in 0..d {
                for g in &mut gram[j * d..j * d + j + 1] {
                    *g = values.next().expect("length checked against the header");
                }
            }
        }
        for j in 0..d {
            for i in 0..j {
                stats.gram[(j, i)] = stats.gram[(i, j)];
            }
        }
        for c in stats.cross.as_mut_slice() {
            *c = values.next().expect("length checked against the header");
        }
        stats.n = n;
        Ok(stats)
    }
}

/// gram += P·diag(w)·Pᵀ for the block P (d×k, column-major `block`), then copies the upper
/// triangle onto the lower one.
fn fold_block(gram: &mut DMatrix<f64>, block: &[f64], weights: &[f64]) {
    let d = gram.nrows();
    let k = weights.len();
    if k == 0 || d == 0 {
        return;
    }
    let p = DMatrixView::from_slice(block, d, k);
    // diag(w)·Pᵀ, k×d.
    let weighted_t = DMatrix::from_fn(k, d, |b, i| weights[b] * block[b * d + i]);
    // Only the upper triangle is needed: for each panel of PANEL columns j0..j1, update rows
    // 0..j1 (the diagonal block is done whole). For d = 256 this is 5/8 of a full product.
    let mut j0 = 0;
    while j0 < d {
        let width = PANEL.min(d - j0);
        let j1 = j0 + width;
        gram.view_mut((0, j0), (j1, width)).gemm(
            1.0,
            &p.rows(0, j1),
            &weighted_t.columns(j0, width),
            1.0,
        );
        j0 = j1;
    }
    for j in 0..d {
        for i in 0..j {
            gram[(j, i)] = gram[(i, j)];
        }
    }
}

/// First bytes of the saved statistics of a ridge ensemble.
const ENSEMBLE_MAGIC: &[u8; 8] = b"APRENSEM";

/// The statistics of an ensemble's members as bytes: one member's alone as
/// [`RidgeStats::to_bytes`], several under a header with the count and each member's length.
pub fn ensemble_to_bytes(members: &[RidgeStats]) -> Vec<u8> {
    if let [one] = members {
        return one.to_bytes();
    }
    let mut out = ENSEMBLE_MAGIC.to_vec();
    out.extend_from_slice(&(members.len() as u32).to_le_bytes());
    for member in members {
        let bytes = member.to_bytes();
        out.extend_from_slice(&(bytes.len() as u64).to_le_bytes());
        out.extend_from_slice(&bytes);
    }
    out
}

/// Reads back [`ensemble_to_bytes`].
pub fn ensemble_from_bytes(bytes: &[u8]) -> Result<Vec<RidgeStats>, LearnError> {
    if !bytes.starts_with(ENSEMBLE_MAGIC) {
        return Ok(vec![RidgeStats::from_bytes(bytes)?]);
    }
    let mut rest = &bytes[ENSEMBLE_MAGIC.len()..];
    let mut take = |n: usize| -> Result<&[u8], LearnError> {
        if rest.len() < n {
            return Err(LearnError::MalformedBytes(
                "the saved ensemble statistics are truncated".into(),
            ));
        }
        let (head, tail) = rest.split_at(n);
        rest = tail;
        Ok(head)
    };
    let word = |bytes: &[u8]| {
        let mut raw = [0u8; 8];
        raw[..bytes.len()].copy_from_slice(bytes);
        u64::from_le_bytes(raw)
    };
    let count = word(take(4)?) as usize;
    let mut members = Vec::with_capacity(count.min(1024));
    for _ in 0..count {
        let len = word(take(8)?) as usize;
        members.push(RidgeStats::from_bytes(take(len)?)?);
    }
    Ok(members)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    /// N samples of y = A x + c + noise, with φ = [x, 1].
    fn linear_data(n: usize, noise: f64, seed: u64) -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
        let a = DMatrix::from_row_slice(2, 3, &[1.5, -2.0, 0.5, 0.25, 3.0, -1.0]);
        let c = [0.7, -0.3];
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut phis = DMatrix::zeros(n, 4);
        let mut ys = DMatrix::zeros(n, 2);
        for i in 0..n {
            for j in 0..3 {
                phis[(i, j)] = rng.sample::<f64, _>(StandardNormal);
            }
            phis[(i, 3)] = 1.0;
            for k in 0..2 {
                let mut y = c[k] + noise * rng.sample::<f64, _>(StandardNormal);
                for j in 0..3 {
                    y += a[(k, j)] * phis[(i, j)];
                }
                ys[(i, k)] = y;
            }
        }
        (a, phis, ys)
    }

    fn stats_of(
        phis: &DMatrix<f64>,
        ys: &DMatrix<f64>,
        rows: std::ops::Range<usize>,
    ) -> RidgeStats {
        let mut stats = RidgeStats::new(phis.ncols(), ys.ncols());
        for i in rows {
            let phi: Vec<f64> = phis.row(i).iter().copied().collect();
            let y: Vec<f64> = ys.row(i).iter().copied().collect();
            stats.add(&phi, &y);
        }
        stats
    }

    #[test]
    fn recovers_linear_map_and_offset() {
        let (a, phis, ys) = linear_data(5000, 0.01, 11);
        let stats = stats_of(&phis, &ys, 0..5000);
        assert_eq!(stats.count(), 5000);
        let w = stats.solve(1e-6).expect("solvable");
        assert_eq!(w.shape(), (2, 4));
        for k in 0..2 {
            for j in 0..3 {
                assert!(
                    (w[(k, j)] - a[(k, j)]).abs() < 1e-3,
                    "A[{k},{j}] = {}",
                    w[(k, j)]
                );
            }
        }
        assert!((w[(0, 3)] - 0.7).abs() < 1e-3);
        assert!((w[(1, 3)] + 0.3).abs() < 1e-3);
    }

    #[test]
    fn incremental_equals_closed_form() {
        let (_, phis, ys) = linear_data(500, 0.5, 12);
        let stats = stats_of(&phis, &ys, 0..500);
        let lambda = 0.3;
        let w = stats.solve(lambda).expect("solvable");
        let gram = phis.transpose() * &phis + DMatrix::identity(4, 4) * lambda;
        let closed = gram
            .lu()
            .solve(&(phis.transpose() * &ys))
            .expect("invertible")
            .transpose();
        assert!((w - closed).amax() < 1e-9);
    }

    #[test]
    fn weighted_blocks_equal_weighted_closed_form() {
        // 300 samples: two full buffered blocks plus a partial one, with varied weights.
        let (_, phis, ys) = linear_data(300, 0.5, 18);
        let weights: Vec<f64> = (0..300).map(|i| 0.25 + (i % 7) as f64 * 0.5).collect();
        let mut stats = RidgeStats::new(4, 2);
        for (i, &weight) in weights.iter().enumerate() {
            let phi: Vec<f64> = phis.row(i).iter().copied().collect();
            let y: Vec<f64> = ys.row(i).iter().copied().collect();
            stats.add_weighted(&phi, &y, weight);
        }
        let w_diag = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(weights));
        let gram = phis.transpose() * &w_diag * &phis + DMatrix::identity(4, 4) * 0.5;
        let closed = gram
            .lu()
            .solve(&(phis.transpose() * &w_diag * &ys))
            .expect("invertible")
            .transpose();
        assert!((stats.solve(0.5).expect("ok") - &closed).amax() < 1e-9);
        let back = RidgeStats::from_bytes(&stats.to_bytes()).expect("valid bytes");
        assert_eq!(back, stats);
        assert_eq!(back.solve(0.5), stats.solve(0.5));
    }

    #[test]
    fn weighted_add_equals_repeated_add() {
        let (_, phis, ys) = linear_data(50, 0.5, 13);
        let mut twice = RidgeStats::new(4, 2);
        let mut weighted = RidgeStats::new(4, 2);
        for i in 0..50 {
            let phi: Vec<f64> = phis.row(i).iter().copied().collect();
            let y: Vec<f64> = ys.row(i).iter().copied().collect();
            twice.add(&phi, &y);
            twice.add(&phi, &y);
            weighted.add_weighted(&phi, &y, 2.0);
        }
        let (a, b) = (
            twice.solve(1.0).expect("ok"),
            weighted.solve(1.0).expect("ok"),
        );
        assert!((a - b).amax() < 1e-12);
    }

    #[test]
    fn merge_of_halves_equals_all() {
        let (_, phis, ys) = linear_data(300, 0.5, 14);
        let all = stats_of(&phis, &ys, 0..300);
        let mut first = stats_of(&phis, &ys, 0..150);
        let second = stats_of(&phis, &ys, 150..300);
        first.merge(&second).expect("same shapes");
        assert_eq!(first.count(), 300);
        let (a, b) = (all.solve(0.1).expect("ok"), first.solve(0.1).expect("ok"));
        assert!((a - b).amax() < 1e-9);
        assert!(first.merge(&RidgeStats::new(5, 2)).is_err());
        assert!(first.merge(&RidgeStats::new(4, 3)).is_err());
    }

    #[test]
    fn bytes_round_trip_exactly() {
        let (_, phis, ys) = linear_data(100, 0.5, 15);
        let stats = stats_of(&phis, &ys, 0..100);
        let bytes = stats.to_bytes();
        assert_eq!(bytes.len(), HEADER_LEN + 8 * (10 + 8));
        let back = RidgeStats::from_bytes(&bytes).expect("valid bytes");
        assert_eq!(back, stats);
        assert_eq!(back.to_bytes(), bytes);
        let empty = RidgeStats::new(0, 0);
        assert_eq!(
            RidgeStats::from_bytes(&empty.to_bytes()).expect("valid"),
            empty
        );
    }

    #[test]
    fn malformed_bytes_are_rejected() {
        let (_, phis, ys) = linear_data(10, 0.5, 16);
        let bytes = stats_of(&phis, &ys, 0..10).to_bytes();
        for cut in [0, 7, HEADER_LEN - 1, HEADER_LEN, bytes.len() - 1] {
            assert!(matches!(
                RidgeStats::from_bytes(&bytes[..cut]),
                Err(LearnError::MalformedBytes(_))
            ));
        }
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(RidgeStats::from_bytes(&longer).is_err());
        let mut bad_magic = bytes.clone();
        bad_magic[0] = b'X';
        assert!(RidgeStats::from_bytes(&bad_magic).is_err());
        let mut bad_version = bytes.clone();
        bad_version[8] = 9;
        assert!(RidgeStats::from_bytes(&bad_version).is_err());
        let mut huge = bytes;
        huge[12..20].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(RidgeStats::from_bytes(&huge).is_err());
    }

    #[test]
    fn bad_lambda_and_poisoned_stats_are_rejected() {
        let mut stats = RidgeStats::new(2, 1);
        stats.add(&[1.0, 1.0], &[2.0]);
        for lambda in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(matches!(
                stats.solve(lambda),
                Err(LearnError::InvalidLambda(_))
            ));
        }
        assert_eq!(
            RidgeStats::new(3, 2).solve(1.0).expect("ok"),
            DMatrix::zeros(2, 3)
        );
        stats.add(&[f64::NAN, 1.0], &[1.0]);
        assert!(stats.solve(1.0).is_err());
    }

    #[test]
    fn removing_a_sample_undoes_adding_it() {
        let mut stats = RidgeStats::new(3, 1);
        let mut reference = RidgeStats::new(3, 1);
        for k in 0..50 {
            let phi = [1.0, k as f64 / 10.0, (k % 7) as f64];
            stats.add(&phi, &[k as f64]);
            reference.add(&phi, &[k as f64]);
        }
        stats.add(&[1.0, 2.0, 3.0], &[9.0]);
        stats.remove(&[1.0, 2.0, 3.0], &[9.0]);
        assert_eq!(stats.count(), 50);
        let (a, b) = (
            stats.solve(0.1).expect("solves"),
            reference.solve(0.1).expect("solves"),
        );
        assert!((a - b).abs().max() < 1e-9);
    }

    #[test]
    fn ensemble_statistics_round_trip() {
        let mut members = vec![RidgeStats::new(3, 1); 2];
        members[0].add(&[1.0, 2.0, 1.0], &[0.5]);
        members[1].add_weighted(&[0.0, 1.0, 1.0], &[1.5], 2.0);
        let back = ensemble_from_bytes(&ensemble_to_bytes(&members)).expect("round trip");
        assert_eq!(back, members);
        let one = ensemble_from_bytes(&ensemble_to_bytes(&members[..1])).expect("one member");
        assert_eq!(one, members[..1].to_vec());
        assert!(ensemble_from_bytes(&ensemble_to_bytes(&members)[..20]).is_err());
    }
}
