//! The classical code: PCA, then product quantization (PCA+PQ).
//!
//! Why it is here: a learned tokenizer has to beat the strongest simple
//! code of the same shape before anyone trains a VLA on its codes, and
//! transform coding is that code. A chunk's active values (H x S_active,
//! time-major, padded tail steps included as the baselines encode them) are
//! centred and projected onto the top `P` principal axes of the training
//! chunks; the `P` coefficients are dealt into `L` groups, and each group
//! is one token: the index of its nearest entry in a `K`-entry k-means
//! codebook over that group's coefficients. So the code is FACT's own shape
//! (L tokens of log2 K bits, every id of every position decodes), and
//! decoding is a sum of `L` codebook entries mapped back through the basis.
//!
//! # Fit
//!
//! * Covariance of the centred training values, each entry summed over the
//!   chunks in order (f64), so the matrix does not depend on the thread count.
//! * Principal axes by a symmetric eigendecomposition ([`super::eigen`]),
//!   sorted by variance, each axis' sign fixed by its largest component.
//! * Dealing ([`Deal`]): `balanced` gives the coefficients, largest variance
//!   first, to the group with the smallest summed log-variance
//!   (`ln(var_i / var_P)`, at least 0) that has room (`ceil(P / L)` each), so
//!   every token carries a similar share of the chunk's rate;
//!   `round_robin` deals them in turn; `contiguous` gives each group a run
//!   of consecutive axes.
//! * Codebooks: k-means++ seeded per group (`Rng::stream(seed, group)`),
//!   then a fixed number of Lloyd iterations; an empty cluster takes the
//!   point farthest from its centroid. Assignment runs in parallel per
//!   point and the centroid sums run in point order, so the bytes are the
//!   same for any thread count.
//! * `union_slots`: one code for several embodiments, over the union of
//!   their slots in the unified table; a chunk's unfilled slots enter as 0
//!   and decode to whatever the code gives (no statistics un-normalize
//!   them, and no score reads them).
//! * Everything is stored in f32 and the fitted tokenizer is assembled
//!   from the stored values, so a loaded model encodes bit-identically to
//!   the one that was fitted.
//!
//! # Saved form
//!
//! `pq.json` (format, config, layout, the groups' axis indices, the
//! training variance of each kept axis and the xxh3 of the tensor file)
//! and `pq.safetensors`: `mean` [D], `basis` [P, D] (row i = axis i) and
//! `codebooks` [L, K, ceil(P/L)] (a group with fewer axes is zero-padded).
//! FORMAT.md, "Baseline tokenizers", documents both; `python/vla_stream`
//! decodes them with numpy alone.

use std::path::Path;

use rayon::prelude::*;
use safetensors::{tensor::TensorView, Dtype, SafeTensors};
use serde::{Deserialize, Serialize};

use super::eigen::symmetric_eigen;
use super::{check_format, read_file, write_file, xxh3_hex, Layout};
use crate::{ActionTokenizer, ChunkBatch, Rng, TokenizeError};

pub(crate) const META_FILE: &str = "pq.json";
pub(crate) const TENSOR_FILE: &str = "pq.safetensors";
const FORMAT: &str = "pq-tokenizer";
const VERSION: u32 = 1;
const MAX_CODEBOOK: usize = 1 << 16;

/// How the principal coefficients are dealt to tokens (module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Deal {
    #[default]
    Balanced,
    RoundRobin,
    Contiguous,
}

/// What a PCA+PQ tokenizer is fitted with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PqConfig {
    /// Tokens per chunk (L).
    pub tokens: usize,
    /// Entries per token's codebook (K): the vocabulary.
    pub codebook: usize,
    /// Principal axes kept (P); 0 = 8 per token, at most the chunk's values.
    pub coefficients: usize,
    pub deal: Deal,
    /// Lloyd iterations after k-means++ (fixed: no tolerance to hit).
    pub iterations: usize,
    pub seed: u64,
    /// One code over the union of the training chunks' slots (several
    /// embodiments; a chunk's unfilled slots enter as 0) instead of one
    /// embodiment's slots.
    #[serde(skip_serializing_if = "is_false")]
    pub union_slots: bool,
}

fn is_false(b: &bool) -> bool {
    !*b
}

impl Default for PqConfig {
    fn default() -> Self {
        PqConfig {
            tokens: 16,
            codebook: 4096,
            coefficients: 0,
            deal: Deal::Balanced,
            iterations: 40,
            seed: 0,
            union_slots: false,
        }
    }
}

impl PqConfig {
    pub fn validate(&self) -> Result<(), TokenizeError> {
        let bad =
            |field: &'static str, reason: String| Err(TokenizeError::Config { field, reason });
        if self.tokens == 0 {
            return bad("tokens", "must be >= 1".into());
        }
        if !(2..=MAX_CODEBOOK).contains(&self.codebook) {
            return bad(
                "codebook",
                format!("must be in 2..={MAX_CODEBOOK}, got {}", self.codebook),
            );
        }
        if self.coefficients != 0 && self.coefficients < self.tokens {
            return bad(
                "coefficients",
                format!(
                    "{} axes cannot fill {} tokens (0 = 8 per token)",
                    self.coefficients, self.tokens
                ),
            );
        }
        if self.iterations == 0 {
            return bad("iterations", "must be >= 1".into());
        }
        Ok(())
    }

    /// Axes kept for chunks of `values` active values.
    fn axes(&self, values: usize) -> usize {
        let p = if self.coefficients == 0 {
            8 * self.tokens
        } else {
            self.coefficients
        };
        p.min(values)
    }
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct PqFile {
    format: String,
    version: u32,
    config: PqConfig,
    layout: Layout,
    /// Axis indices of each token, in the order its codebook stores them.
    groups: Vec<Vec<usize>>,
    /// Training variance along each kept axis.
    variances: Vec<f64>,
    /// Summed training variance of all axes (the covariance's trace).
    total_variance: f64,
    tensors_xxh3: String,
}

/// One token's codebook, with the layout nearest-entry search uses.
#[derive(Clone, Debug)]
struct Codebook {
    dims: usize,
    /// [K, dims], entry-major.
    entries: Vec<f32>,
    /// [dims, K], dimension-major: the search's inner loop runs over K.
    by_dim: Vec<f32>,
    /// Squared norm of each entry.
    norms: Vec<f32>,
}

impl Codebook {
    fn new(entries: Vec<f32>, dims: usize) -> Codebook {
        let k = entries.len() / dims;
        let mut by_dim = vec![0f32; entries.len()];
        for (e, row) in entries.chunks_exact(dims).enumerate() {
            for (j, &v) in row.iter().enumerate() {
                by_dim[j * k + e] = v;
            }
        }
        let norms = entries
            .chunks_exact(dims)
            .map(|r| r.iter().map(|v| v * v).sum())
            .collect();
        Codebook {
            dims,
            entries,
            by_dim,
            norms,
        }
    }

    fn len(&self) -> usize {
        self.norms.len()
    }

    /// Index of the entry nearest to `x` (the first of equals), and its
    /// squared distance.
    fn nearest(&self, x: &[f32], scratch: &mut Vec<f32>) -> (u32, f32) {
        let k = self.len();
        scratch.clear();
        scratch.extend_from_slice(&self.norms);
        for (j, &xj) in x.iter().enumerate() {
            let col = &self.by_dim[j * k..(j + 1) * k];
            let m = -2.0 * xj;
            for (s, &c) in scratch.iter_mut().zip(col) {
                *s += m * c;
            }
        }
        let mut best = (0usize, f32::INFINITY);
        for (i, &s) in scratch.iter().enumerate() {
            if s < best.1 {
                best = (i, s);
            }
        }
        let xx: f32 = x.iter().map(|v| v * v).sum();
        (best.0 as u32, (best.1 + xx).max(0.0))
    }

    fn entry(&self, i: usize) -> &[f32] {
        &self.entries[i * self.dims..(i + 1) * self.dims]
    }
}

/// A fitted PCA+PQ tokenizer; see the module docs.
#[derive(Clone, Debug)]
pub struct Pq {
    config: PqConfig,
    layout: Layout,
    groups: Vec<Vec<usize>>,
    variances: Vec<f64>,
    total_variance: f64,
    /// [D]
    mean: Vec<f32>,
    /// [P, D]
    basis: Vec<f32>,
    codebooks: Vec<Codebook>,
    meta_bytes: Vec<u8>,
    tensor_bytes: Vec<u8>,
    id: String,
}

impl Pq {
    /// Fits on `train` (one embodiment: every chunk shares the first one's
    /// slot mask).
    pub fn fit(config: &PqConfig, train: &ChunkBatch) -> Result<Pq, TokenizeError> {
        config.validate()?;
        let layout = match config.union_slots {
            true => Layout::union_of(train)?,
            false => Layout::from_train(train)?,
        };
        if train.n < config.codebook {
            return Err(TokenizeError::InvalidInput(format!(
                "{} training chunks cannot fill a {}-entry codebook",
                train.n, config.codebook
            )));
        }
        let d = layout.values();
        let x = gather_all(&layout, train);
        let mean = column_mean(&x, d);
        let cov = covariance(&x, &mean, d);
        let (values, vectors) = symmetric_eigen(&cov, d);
        let p = config.axes(d);
        let variances: Vec<f64> = values[..p].iter().map(|v| v.max(0.0)).collect();
        let groups = deal(&variances, config.tokens, config.deal);
        let mean: Vec<f32> = mean.iter().map(|&v| v as f32).collect();
        let basis: Vec<f32> = vectors[..p].iter().flatten().map(|&v| v as f32).collect();
        let coefs = project_all(&x, &mean, &basis, d, p);
        let codebooks: Vec<Vec<f32>> = groups
            .par_iter()
            .enumerate()
            .map(|(g, axes)| {
                let pts = group_points(&coefs, p, axes);
                let mut rng = Rng::stream(config.seed, g as u64);
                kmeans(
                    &pts,
                    axes.len(),
                    config.codebook,
                    config.iterations,
                    &mut rng,
                )
            })
            .collect();
        let tensor_bytes = tensors_bytes(&mean, &basis, &codebooks, &groups, config.codebook)?;
        let file = PqFile {
            format: FORMAT.into(),
            version: VERSION,
            config: config.clone(),
            layout,
            groups,
            variances,
            total_variance: (0..d).map(|i| cov[i * d + i]).sum(),
            tensors_xxh3: xxh3_hex(&[&tensor_bytes]),
        };
        Ok(Pq::assemble(file, mean, basis, codebooks, tensor_bytes))
    }

    fn assemble(
        file: PqFile,
        mean: Vec<f32>,
        basis: Vec<f32>,
        codebooks: Vec<Vec<f32>>,
        tensor_bytes: Vec<u8>,
    ) -> Pq {
        let mut meta_bytes = serde_json::to_vec_pretty(&file).expect("plain struct serializes");
        meta_bytes.push(b'\n');
        let id = format!(
            "pq-L{}-K{}-{}",
            file.config.tokens,
            file.config.codebook,
            xxh3_hex(&[&meta_bytes, &tensor_bytes])
        );
        let codebooks = codebooks
            .into_iter()
            .zip(&file.groups)
            .map(|(c, g)| Codebook::new(c, g.len()))
            .collect();
        Pq {
            config: file.config,
            layout: file.layout,
            groups: file.groups,
            variances: file.variances,
            total_variance: file.total_variance,
            mean,
            basis,
            codebooks,
            meta_bytes,
            tensor_bytes,
            id,
        }
    }

    /// Writes `pq.json` and `pq.safetensors` into `dir` (created if needed).
    pub fn save(&self, dir: &Path) -> Result<(), TokenizeError> {
        write_file(dir, TENSOR_FILE, &self.tensor_bytes)?;
        write_file(dir, META_FILE, &self.meta_bytes)
    }

    pub fn load(dir: &Path) -> Result<Pq, TokenizeError> {
        let path = dir.join(META_FILE);
        let bad = |reason: String| TokenizeError::BadCheckpoint {
            path: path.clone(),
            reason,
        };
        let file: PqFile = serde_json::from_slice(&read_file(dir, META_FILE)?)
            .map_err(|e| bad(format!("not a PCA+PQ tokenizer file: {e}")))?;
        check_format(&path, (&file.format, file.version), (FORMAT, VERSION))?;
        file.config.validate().map_err(|e| bad(e.to_string()))?;
        file.layout.validate(&path)?;
        let tensor_bytes = read_file(dir, TENSOR_FILE)?;
        if xxh3_hex(&[&tensor_bytes]) != file.tensors_xxh3 {
            return Err(bad(format!(
                "{TENSOR_FILE} does not match the checksum recorded here (partial or mixed write?)"
            )));
        }
        let (mean, basis, codebooks) = read_tensors(&file, &tensor_bytes)
            .map_err(|reason| bad(format!("{TENSOR_FILE}: {reason}")))?;
        Ok(Pq::assemble(file, mean, basis, codebooks, tensor_bytes))
    }

    pub fn config(&self) -> &PqConfig {
        &self.config
    }

    /// Axis indices of each token.
    pub fn groups(&self) -> &[Vec<usize>] {
        &self.groups
    }

    /// Training variance along each kept principal axis.
    pub fn variances(&self) -> &[f64] {
        &self.variances
    }

    /// Unified-slot indices this tokenizer encodes, ascending.
    pub fn active_slots(&self) -> &[usize] {
        &self.layout.active_slots
    }

    /// The chunk shape [H, S] it was fitted on.
    pub fn shape(&self) -> (usize, usize) {
        (self.layout.horizon, self.layout.slots)
    }

    /// Shapes and finiteness; one embodiment's slot mask, or with
    /// `union_slots` any mask within the fitted slots.
    fn check(&self, chunks: &ChunkBatch) -> Result<(), TokenizeError> {
        match self.config.union_slots {
            true => self.layout.check_within(chunks),
            false => self.layout.check(chunks),
        }
    }

    /// Summed training variance over all axes, kept or not.
    pub fn total_variance(&self) -> f64 {
        self.total_variance
    }

    fn encode_one(&self, x: &[f64], coefs: &mut Vec<f32>, scratch: &mut Vec<f32>) -> Vec<u32> {
        project(x, &self.mean, &self.basis, coefs);
        let mut point = Vec::with_capacity(8);
        self.groups
            .iter()
            .zip(&self.codebooks)
            .map(|(axes, cb)| {
                point.clear();
                point.extend(axes.iter().map(|&a| coefs[a]));
                cb.nearest(&point, scratch).0
            })
            .collect()
    }

    fn decode_one(&self, code: &[u32], values: &mut Vec<f64>) {
        let d = self.layout.values();
        values.clear();
        values.extend(self.mean.iter().map(|&m| m as f64));
        for ((axes, cb), &t) in self.groups.iter().zip(&self.codebooks).zip(code) {
            for (&a, &c) in axes.iter().zip(cb.entry(t as usize)) {
                let row = &self.basis[a * d..(a + 1) * d];
                for (v, &b) in values.iter_mut().zip(row) {
                    *v += c as f64 * b as f64;
                }
            }
        }
    }
}

impl ActionTokenizer for Pq {
    fn id(&self) -> String {
        self.id.clone()
    }

    fn code_len(&self) -> Option<usize> {
        Some(self.config.tokens)
    }

    fn vocab_size(&self) -> usize {
        self.config.codebook
    }

    fn encode(&self, chunks: &ChunkBatch) -> Result<Vec<Vec<u32>>, TokenizeError> {
        self.check(chunks)?;
        Ok((0..chunks.n)
            .into_par_iter()
            .map_init(
                || (Vec::new(), Vec::new(), Vec::new()),
                |(x, coefs, scratch), b| {
                    self.layout.gather(chunks, b, x);
                    self.encode_one(x, coefs, scratch)
                },
            )
            .collect())
    }

    fn decode(&self, codes: &[Vec<u32>], _seed: u64) -> Result<Vec<f32>, TokenizeError> {
        let (l, k) = (self.config.tokens, self.config.codebook);
        for (index, c) in codes.iter().enumerate() {
            if c.len() != l {
                return Err(TokenizeError::InvalidCode {
                    index,
                    reason: format!("{} tokens, expected {l}", c.len()),
                });
            }
            if let Some(&t) = c.iter().find(|&&t| t as usize >= k) {
                return Err(TokenizeError::InvalidCode {
                    index,
                    reason: format!("token {t} outside the {k}-entry codebook"),
                });
            }
        }
        let per = self.layout.horizon * self.layout.slots;
        let mut out = vec![0f32; codes.len() * per];
        out.par_chunks_mut(per).zip(codes.par_iter()).for_each_init(
            Vec::new,
            |values, (out, c)| {
                self.decode_one(c, values);
                self.layout.scatter(values, out);
            },
        );
        Ok(out)
    }
}

/// Every chunk's active values, [n, D] row-major.
pub(super) fn gather_all(layout: &Layout, train: &ChunkBatch) -> Vec<f64> {
    let mut x = Vec::with_capacity(train.n * layout.values());
    let mut row = Vec::new();
    for b in 0..train.n {
        layout.gather(train, b, &mut row);
        x.extend_from_slice(&row);
    }
    x
}

pub(super) fn column_mean(x: &[f64], d: usize) -> Vec<f64> {
    let n = x.len() / d;
    let mut mean = vec![0f64; d];
    for row in x.chunks_exact(d) {
        for (m, &v) in mean.iter_mut().zip(row) {
            *m += v;
        }
    }
    mean.iter_mut().for_each(|m| *m /= n as f64);
    mean
}

/// Sample covariance [d, d] of the rows of `x` about `mean`. Rows of the
/// matrix are computed in tiles in parallel; each entry is one sum over the
/// chunks in order.
pub(super) fn covariance(x: &[f64], mean: &[f64], d: usize) -> Vec<f64> {
    const TILE: usize = 32;
    let n = x.len() / d;
    let centred: Vec<f64> = x
        .chunks_exact(d)
        .flat_map(|r| r.iter().zip(mean).map(|(v, m)| v - m))
        .collect();
    let tiles: Vec<Vec<f64>> = (0..d.div_ceil(TILE))
        .into_par_iter()
        .map(|t| {
            let rows = t * TILE..((t + 1) * TILE).min(d);
            let mut acc = vec![0f64; rows.len() * d];
            for r in centred.chunks_exact(d) {
                for (i, a) in rows.clone().zip(acc.chunks_exact_mut(d)) {
                    let xi = r[i];
                    for (s, &xj) in a[rows.start..].iter_mut().zip(&r[rows.start..]) {
                        *s += xi * xj;
                    }
                }
            }
            acc
        })
        .collect();
    let mut cov = vec![0f64; d * d];
    let denom = (n.max(2) - 1) as f64;
    for (t, acc) in tiles.iter().enumerate() {
        for (k, a) in acc.chunks_exact(d).enumerate() {
            let i = t * TILE + k;
            for j in t * TILE..d {
                cov[i * d + j] = a[j] / denom;
                cov[j * d + i] = a[j] / denom;
            }
        }
    }
    cov
}

/// Groups of axis indices, one per token (module docs, "Dealing").
fn deal(variances: &[f64], tokens: usize, how: Deal) -> Vec<Vec<usize>> {
    let p = variances.len();
    let room = p.div_ceil(tokens);
    let mut groups = vec![Vec::new(); tokens];
    match how {
        Deal::RoundRobin => (0..p).for_each(|a| groups[a % tokens].push(a)),
        Deal::Contiguous => (0..p).for_each(|a| groups[a / room].push(a)),
        Deal::Balanced => {
            let floor = variances.last().copied().unwrap_or(0.0).max(1e-30);
            let mut load = vec![0f64; tokens];
            for (a, &v) in variances.iter().enumerate() {
                let g = (0..tokens)
                    .filter(|&g| groups[g].len() < room)
                    .min_by(|&x, &y| load[x].total_cmp(&load[y]).then(x.cmp(&y)))
                    .expect("p <= tokens * room");
                groups[g].push(a);
                load[g] += (v.max(1e-30) / floor).ln().max(0.0);
            }
        }
    }
    // A token with no axis (P < L cannot happen: validate) would be dead.
    groups.retain(|g| !g.is_empty());
    groups
}

/// `coefs[i] = (x - mean) . basis[i]`, for every kept axis.
fn project(x: &[f64], mean: &[f32], basis: &[f32], coefs: &mut Vec<f32>) {
    let d = mean.len();
    coefs.clear();
    coefs.extend(basis.chunks_exact(d).map(|axis| {
        let mut s = 0f64;
        for ((&v, &m), &b) in x.iter().zip(mean).zip(axis) {
            s += (v - m as f64) * b as f64;
        }
        s as f32
    }));
}

fn project_all(x: &[f64], mean: &[f32], basis: &[f32], d: usize, p: usize) -> Vec<f32> {
    let mut out = vec![0f32; (x.len() / d) * p];
    out.par_chunks_mut(p)
        .zip(x.par_chunks(d))
        .for_each_init(Vec::new, |c, (out, row)| {
            project(row, mean, basis, c);
            out.copy_from_slice(c);
        });
    out
}

fn group_points(coefs: &[f32], p: usize, axes: &[usize]) -> Vec<f32> {
    coefs
        .chunks_exact(p)
        .flat_map(|c| axes.iter().map(move |&a| c[a]))
        .collect()
}

fn sq_dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// k-means++ seeding, then `iterations` Lloyd steps; [k, dims] centroids.
fn kmeans(points: &[f32], dims: usize, k: usize, iterations: usize, rng: &mut Rng) -> Vec<f32> {
    let mut centroids = kmeans_pp(points, dims, k, rng);
    let n = points.len() / dims;
    for _ in 0..iterations {
        let cb = Codebook::new(centroids.clone(), dims);
        let assigned: Vec<(u32, f32)> = points
            .par_chunks(dims)
            .map_init(Vec::new, |s, x| cb.nearest(x, s))
            .collect();
        let mut sums = vec![0f64; k * dims];
        let mut counts = vec![0usize; k];
        for (x, &(c, _)) in points.chunks_exact(dims).zip(&assigned) {
            let c = c as usize;
            counts[c] += 1;
            for (s, &v) in sums[c * dims..(c + 1) * dims].iter_mut().zip(x) {
                *s += v as f64;
            }
        }
        for ((cen, sum), &count) in centroids
            .chunks_exact_mut(dims)
            .zip(sums.chunks_exact(dims))
            .zip(&counts)
        {
            if count > 0 {
                for (c, &s) in cen.iter_mut().zip(sum) {
                    *c = (s / count as f64) as f32;
                }
            }
        }
        let empty: Vec<usize> = (0..k).filter(|&c| counts[c] == 0).collect();
        if !empty.is_empty() {
            let mut far: Vec<usize> = (0..n).collect();
            far.sort_by(|&a, &b| assigned[b].1.total_cmp(&assigned[a].1).then(a.cmp(&b)));
            for (c, &i) in empty.iter().zip(&far) {
                centroids[c * dims..(c + 1) * dims]
                    .copy_from_slice(&points[i * dims..(i + 1) * dims]);
            }
        }
    }
    centroids
}

/// k-means++ (Arthur & Vassilvitskii 2007): each next centre is a point
/// drawn with probability proportional to its squared distance to the
/// nearest centre so far.
fn kmeans_pp(points: &[f32], dims: usize, k: usize, rng: &mut Rng) -> Vec<f32> {
    let n = points.len() / dims;
    let point = |i: usize| &points[i * dims..(i + 1) * dims];
    let mut centroids = Vec::with_capacity(k * dims);
    let first = (rng.next_u64() % n as u64) as usize;
    centroids.extend_from_slice(point(first));
    let mut dist: Vec<f32> = points
        .par_chunks(dims)
        .map(|x| sq_dist(x, point(first)))
        .collect();
    let mut chosen = vec![false; n];
    chosen[first] = true;
    for _ in 1..k {
        let total: f64 = dist.iter().map(|&v| v as f64).sum();
        let next = if total > 0.0 {
            let target = rng.uniform() * total;
            let mut acc = 0f64;
            let mut pick = n - 1;
            for (i, &v) in dist.iter().enumerate() {
                acc += v as f64;
                if acc > target && v > 0.0 {
                    pick = i;
                    break;
                }
            }
            pick
        } else {
            // Every point sits on a centre: take the next unused one.
            (0..n).find(|&i| !chosen[i]).unwrap_or(0)
        };
        chosen[next] = true;
        let c = point(next).to_vec();
        dist.par_iter_mut()
            .zip(points.par_chunks(dims))
            .for_each(|(d, x)| *d = d.min(sq_dist(x, &c)));
        centroids.extend_from_slice(&c);
    }
    centroids
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn tensors_bytes(
    mean: &[f32],
    basis: &[f32],
    codebooks: &[Vec<f32>],
    groups: &[Vec<usize>],
    k: usize,
) -> Result<Vec<u8>, TokenizeError> {
    let dmax = groups.iter().map(Vec::len).max().unwrap_or(0);
    let mut padded = vec![0f32; groups.len() * k * dmax];
    for (g, (cb, axes)) in codebooks.iter().zip(groups).enumerate() {
        for (e, row) in cb.chunks_exact(axes.len()).enumerate() {
            let at = (g * k + e) * dmax;
            padded[at..at + row.len()].copy_from_slice(row);
        }
    }
    let d = mean.len();
    let bufs = [
        ("basis", f32_bytes(basis), vec![basis.len() / d, d]),
        ("codebooks", f32_bytes(&padded), vec![groups.len(), k, dmax]),
        ("mean", f32_bytes(mean), vec![d]),
    ];
    let views = bufs
        .iter()
        .map(|(name, bytes, shape)| {
            TensorView::new(Dtype::F32, shape.clone(), bytes).map(|v| (*name, v))
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| TokenizeError::InvalidInput(format!("safetensors: {e}")))?;
    safetensors::serialize(views, None)
        .map_err(|e| TokenizeError::InvalidInput(format!("safetensors: {e}")))
}

type Tensors = (Vec<f32>, Vec<f32>, Vec<Vec<f32>>);

fn read_tensors(file: &PqFile, bytes: &[u8]) -> Result<Tensors, String> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| e.to_string())?;
    let get = |name: &str, shape: &[usize]| -> Result<Vec<f32>, String> {
        let t = st.tensor(name).map_err(|e| format!("{name}: {e}"))?;
        if t.dtype() != Dtype::F32 || t.shape() != shape {
            return Err(format!(
                "{name} is {:?} {:?}, expected F32 {shape:?}",
                t.dtype(),
                t.shape()
            ));
        }
        let v: Vec<f32> = t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        match v.iter().all(|x| x.is_finite()) {
            true => Ok(v),
            false => Err(format!("{name} holds a non-finite value")),
        }
    };
    let d = file.layout.values();
    let p = file.variances.len();
    let (l, k) = (file.groups.len(), file.config.codebook);
    let dmax = file.groups.iter().map(Vec::len).max().unwrap_or(0);
    let mut axes: Vec<usize> = file.groups.iter().flatten().copied().collect();
    axes.sort_unstable();
    if p == 0 || p > d || axes != (0..p).collect::<Vec<_>>() {
        return Err(format!(
            "groups do not deal the {p} axes once each (chunk of {d} values)"
        ));
    }
    let mean = get("mean", &[d])?;
    let basis = get("basis", &[p, d])?;
    let padded = get("codebooks", &[l, k, dmax])?;
    let codebooks = file
        .groups
        .iter()
        .enumerate()
        .map(|(g, axes)| {
            (0..k)
                .flat_map(|e| {
                    let at = (g * k + e) * dmax;
                    padded[at..at + axes.len()].to_vec()
                })
                .collect()
        })
        .collect();
    Ok((mean, basis, codebooks))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{OwnedChunks, SyntheticChunks};

    fn chunks(n: usize, seed: u64) -> OwnedChunks {
        let (h, s) = (10, 6);
        let g = SyntheticChunks::generate(n, h, s, seed, false);
        let mask: Vec<bool> = (0..s).map(|j| j != 4).collect();
        OwnedChunks {
            actions: g.batch().actions.to_vec(),
            slot_mask: (0..n).flat_map(|_| mask.clone()).collect(),
            valid: vec![true; n * h],
            embodiment: vec![0; n],
            n,
            horizon: h,
            slots: s,
        }
    }

    fn cfg(tokens: usize, codebook: usize) -> PqConfig {
        PqConfig {
            tokens,
            codebook,
            iterations: 10,
            ..PqConfig::default()
        }
    }

    #[test]
    fn kmeans_finds_hand_placed_clusters() {
        // Three tight clusters around (0,0), (10,0), (0,10): the centroids
        // must be their means, whatever the seed.
        let centres = [(0.0f32, 0.0f32), (10.0, 0.0), (0.0, 10.0)];
        let offsets = [(-0.1f32, 0.0f32), (0.1, 0.0), (0.0, 0.1), (0.0, -0.1)];
        let mut pts = Vec::new();
        for &(cx, cy) in &centres {
            for &(ox, oy) in &offsets {
                pts.extend_from_slice(&[cx + ox, cy + oy]);
            }
        }
        for seed in 0..5 {
            let c = kmeans(&pts, 2, 3, 5, &mut Rng::new(seed));
            let mut got: Vec<(i32, i32)> = c
                .chunks_exact(2)
                .map(|p| {
                    (
                        (p[0] * 1000.0).round() as i32,
                        (p[1] * 1000.0).round() as i32,
                    )
                })
                .collect();
            got.sort_unstable();
            assert_eq!(got, vec![(0, 0), (0, 10_000), (10_000, 0)], "seed {seed}");
        }
    }

    #[test]
    fn dealing_rules() {
        let var = [90.0, 50.0, 20.0, 10.0, 5.0, 2.0, 1.0, 1.0];
        assert_eq!(
            deal(&var, 2, Deal::Contiguous),
            vec![vec![0, 1, 2, 3], vec![4, 5, 6, 7]]
        );
        assert_eq!(
            deal(&var, 2, Deal::RoundRobin),
            vec![vec![0, 2, 4, 6], vec![1, 3, 5, 7]]
        );
        // ln(var / 1): 4.50, 3.91, 3.00, 2.30, 1.61, 0.69, 0, 0. Greedy:
        // 0 -> g0 (4.50); 1 -> g1 (3.91); 2 -> g1 (6.91); 3 -> g0 (6.80);
        // 4 -> g0 (8.41); 5 -> g1 (7.60); 6 -> g1 (now full); 7 -> g0.
        assert_eq!(
            deal(&var, 2, Deal::Balanced),
            vec![vec![0, 3, 4, 7], vec![1, 2, 5, 6]]
        );
    }

    #[test]
    fn full_rank_code_reconstructs_exactly_and_round_trips() {
        // As many codebook entries as chunks and every axis kept: each chunk
        // is its own centroid, so decode(encode(x)) == x up to f32 rounding.
        let data = chunks(48, 7);
        let c = PqConfig {
            coefficients: 50,
            ..cfg(5, 48)
        };
        let pq = Pq::fit(&c, &data.batch()).unwrap();
        assert_eq!(pq.groups().len(), 5);
        let codes = pq.encode(&data.batch()).unwrap();
        let recon = pq.decode(&codes, 0).unwrap();
        for (i, (&r, &x)) in recon.iter().zip(&data.actions).enumerate() {
            let want = if i % 6 == 4 { 0.0 } else { x };
            assert!((r - want).abs() < 1e-4, "value {i}: {x} -> {r}");
        }
        let dir = tempfile::tempdir().unwrap();
        pq.save(dir.path()).unwrap();
        let again = Pq::fit(&c, &data.batch()).unwrap();
        again.save(&dir.path().join("b")).unwrap();
        for f in [META_FILE, TENSOR_FILE] {
            assert_eq!(
                std::fs::read(dir.path().join(f)).unwrap(),
                std::fs::read(dir.path().join("b").join(f)).unwrap(),
                "{f}"
            );
        }
        let loaded = Pq::load(dir.path()).unwrap();
        assert_eq!(loaded.id(), pq.id());
        assert_eq!(loaded.encode(&data.batch()).unwrap(), codes);
    }

    #[test]
    fn union_slots_cover_two_embodiments() {
        // Two embodiments: slots {0, 1, 2} and {2, 3}. One code over the
        // union {0, 1, 2, 3}; each chunk's unfilled slots enter as 0, and a
        // full-rank code with one entry per chunk reconstructs its own slots.
        let mut data = chunks(40, 5);
        let s = data.slots;
        for b in 0..data.n {
            for j in 0..s {
                data.slot_mask[b * s + j] = if b % 2 == 0 { j < 3 } else { j == 2 || j == 3 };
            }
        }
        let c = PqConfig {
            union_slots: true,
            coefficients: 40,
            ..cfg(4, 40)
        };
        assert!(Pq::fit(
            &PqConfig {
                union_slots: false,
                ..c.clone()
            },
            &data.batch()
        )
        .is_err());
        let pq = Pq::fit(&c, &data.batch()).unwrap();
        assert_eq!(pq.active_slots(), &[0, 1, 2, 3]);
        let recon = pq.decode(&pq.encode(&data.batch()).unwrap(), 0).unwrap();
        for (i, (&r, &x)) in recon.iter().zip(&data.actions).enumerate() {
            if data.slot_mask[(i / (s * data.horizon)) * s + i % s] {
                assert!((r - x).abs() < 1e-4, "value {i}: {x} -> {r}");
            }
        }
        // A slot no training chunk filled is refused by name.
        data.slot_mask[5] = true;
        let err = pq.encode(&data.batch()).unwrap_err().to_string();
        assert!(err.contains("slot 5"), "{err}");
    }

    #[test]
    fn bad_codes_and_files_are_refused() {
        let data = chunks(40, 2);
        let pq = Pq::fit(&cfg(4, 16), &data.batch()).unwrap();
        let mut codes = pq.encode(&data.batch()).unwrap();
        assert!(codes
            .iter()
            .all(|c| c.len() == 4 && c.iter().all(|&t| t < 16)));
        codes[2][1] = 16;
        let err = pq.decode(&codes, 0).unwrap_err().to_string();
        assert!(err.contains("sequence 2") && err.contains("16"), "{err}");
        codes[2].pop();
        assert!(pq.decode(&codes, 0).is_err());
        assert!(Pq::fit(&cfg(4, 64), &data.batch()).is_err(), "n < K");
        assert!(Pq::fit(&cfg(0, 16), &data.batch()).is_err());
        let dir = tempfile::tempdir().unwrap();
        pq.save(dir.path()).unwrap();
        let mut t = std::fs::read(dir.path().join(TENSOR_FILE)).unwrap();
        let last = t.len() - 1;
        t[last] ^= 1;
        std::fs::write(dir.path().join(TENSOR_FILE), t).unwrap();
        let err = Pq::load(dir.path()).unwrap_err().to_string();
        assert!(err.contains("checksum"), "{err}");
    }
}
