//! MinkUNeXt (docs/minkunext.md §1): the network struct, its official state_dict layout
//! ([`expected_state_dict`]), the importer that checks every name and shape ([`MinkUNeXt::from_state_dict`]),
//! Kaiming initialisation, and the forward pass — whole (GeM descriptor per batch item) or up to a named layer
//! (local features). The forward reads like the table in §1.2.
//!
//! No file formats (see `weights`) and no point-cloud preprocessing (see `preprocess`) here.

use super::NetError;
use super::config::MinkConfig;
pub use super::layers::Mode;
use super::layers::{BatchNorm, Block, LayerNorm, Linear, SparseConv, concat, gem};
use crate::sparse::{Coord, Pyramid};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Uniform};
use std::collections::HashMap;
use std::sync::atomic::AtomicI64;

/// Per-voxel features of an intermediate layer.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalFeatures {
    /// Voxel coordinates in metres (the voxel's floor corner × quantisation size, as the reference).
    pub coords_m: Vec<nalgebra::Point3<f32>>,
    /// Features, row-major `n × dim`.
    pub features: Vec<f32>,
    /// Feature length.
    pub dim: usize,
}

/// The named layers whose outputs [`MinkUNeXt::forward_until`] can return, in execution order, with the
/// pyramid level (tensor stride 2^level) they live on.
pub const LAYERS: [(&str, usize); 34] = [
    ("conv0p1s1", 0),
    ("bn0", 0),
    ("relu1", 0),
    ("conv1p1s2", 1),
    ("bn1", 1),
    ("relu2", 1),
    ("block1", 1),
    ("conv2p2s2", 2),
    ("bn2", 2),
    ("relu3", 2),
    ("block2", 2),
    ("conv3p4s2", 3),
    ("bn3", 3),
    ("relu4", 3),
    ("block3", 3),
    ("conv4p8s2", 4),
    ("bn4", 4),
    ("relu5", 4),
    ("block4", 4),
    ("convtr4p16s2", 3),
    ("bntr4", 3),
    ("relu6", 3),
    ("block5", 3),
    ("convtr5p8s2", 2),
    ("bntr5", 2),
    ("relu7", 2),
    ("block6", 2),
    ("convtr6p4s2", 1),
    ("bntr6", 1),
    ("relu8", 1),
    ("block7", 1),
    ("final", 1),
    ("gem_input", 1),
    ("descriptor", 1),
];

/// A batch of voxelised clouds ready for the network: the coordinate pyramid (all kernel maps built once) and
/// the stride-1 input features `[N, 1]`.
#[derive(Debug, Clone)]
pub struct SparseInput {
    /// Coordinate maps and kernel maps of every level.
    pub pyramid: Pyramid,
    /// Input features `[N, 1]` (ones in the reference).
    pub features: Tensor,
    /// Number of batch items.
    pub batch_size: usize,
}

impl SparseInput {
    /// Builds the input from per-cloud unique stride-1 voxel coordinates `[x, y, z]` (batch index = position in
    /// `clouds`), features ones.
    pub fn from_clouds(clouds: &[Vec<[i32; 3]>]) -> Result<Self, NetError> {
        let mut coords: Vec<Coord> = Vec::with_capacity(clouds.iter().map(Vec::len).sum());
        for (b, c) in clouds.iter().enumerate() {
            if c.is_empty() {
                return Err(NetError::EmptyCloud);
            }
            coords.extend(c.iter().map(|p| [b as i32, p[0], p[1], p[2]]));
        }
        Self::from_coords(coords, clouds.len())
    }

    /// Builds the input from batched coordinates `[b, x, y, z]`, rows grouped by ascending batch index.
    pub fn from_coords(coords: Vec<Coord>, batch_size: usize) -> Result<Self, NetError> {
        if coords.is_empty() {
            return Err(NetError::EmptyCloud);
        }
        if coords.windows(2).any(|w| w[1][0] < w[0][0])
            || coords.iter().any(|c| c[0] as usize >= batch_size)
        {
            return Err(NetError::BadParameter(
                "batched coordinates must be grouped by ascending batch index below batch_size"
                    .into(),
            ));
        }
        let n = coords.len();
        let pyramid = Pyramid::build(coords, 4)?;
        let features = Tensor::ones((n, 1), DType::F32, &Device::Cpu)?;
        Ok(Self {
            pyramid,
            features,
            batch_size,
        })
    }
}

/// What a forward returns: the descriptor `[B, out]` or the output of a named layer with its level.
#[derive(Debug, Clone)]
pub enum Output {
    /// GeM descriptors, one row per batch item.
    Descriptor(Tensor),
    /// Features `[n, C]` of a named layer on pyramid level `level`.
    Layer {
        /// Pyramid level (tensor stride 2^level).
        level: usize,
        /// The features.
        features: Tensor,
    },
}

/// The MinkUNeXt network.
pub struct MinkUNeXt {
    /// Width configuration.
    pub config: MinkConfig,
    /// Stem conv, K5, 1 → INIT_DIM.
    pub conv0p1s1: SparseConv,
    /// Stem BN.
    pub bn0: BatchNorm,
    /// Encoder strided convs (K2, s2) `conv1p1s2 … conv4p8s2`.
    pub down: [SparseConv; 4],
    /// Encoder BNs `bn1 … bn4`.
    pub down_bn: [BatchNorm; 4],
    /// Encoder blocks `block1 … block4`.
    pub enc: [Block; 4],
    /// Decoder transposed convs `convtr4p16s2, convtr5p8s2, convtr6p4s2`.
    pub up: [SparseConv; 3],
    /// Decoder BNs `bntr4, bntr5, bntr6`.
    pub up_bn: [BatchNorm; 3],
    /// Decoder blocks `block5, block6, block7`.
    pub dec: [Block; 3],
    /// Final 1×1 conv with bias.
    pub final_conv: Linear,
    /// GeM exponent `[1]`.
    pub gem_p: Var,
    /// State-dict entries of modules that exist but are never run (`convtr7p2s2`, `bntr7`, `block8.0`); kept so
    /// that a saved file has every official key, and settable so that [`MinkUNeXt::copy_from`] copies them too.
    pub unused: Vec<(String, Var)>,
    varmap: VarMap,
}

impl std::fmt::Debug for MinkUNeXt {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MinkUNeXt")
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

fn bn_keys(out: &mut Vec<(String, Vec<usize>)>, prefix: &str, c: usize) {
    for s in ["weight", "bias", "running_mean", "running_var"] {
        out.push((format!("{prefix}.bn.{s}"), vec![c]));
    }
    out.push((format!("{prefix}.bn.num_batches_tracked"), vec![]));
}

fn block_keys(out: &mut Vec<(String, Vec<usize>)>, prefix: &str, cin: usize, p: usize) {
    out.push((format!("{prefix}.conv.kernel"), vec![cin, p]));
    let ln = |out: &mut Vec<(String, Vec<usize>)>, n: &str, c: usize| {
        out.push((format!("{prefix}.{n}.weight"), vec![c]));
        out.push((format!("{prefix}.{n}.bias"), vec![c]));
    };
    ln(out, "norm", p);
    out.push((format!("{prefix}.pwconv1.kernel"), vec![27, p, 4 * p]));
    ln(out, "norm1", 4 * p);
    out.push((format!("{prefix}.pwconv2.kernel"), vec![27, 4 * p, p]));
    ln(out, "norm2", p);
    if cin != p {
        out.push((format!("{prefix}.downsample.0.kernel"), vec![cin, p]));
        bn_keys(out, &format!("{prefix}.downsample.1"), p);
    }
}

/// The official state_dict keys and shapes for `config` (171 entries, including the unused `convtr7p2s2`,
/// `bntr7`, `block8.0` and the `.bn.num_batches_tracked` scalars of shape `[]`), in module order.
pub fn expected_state_dict(config: MinkConfig) -> Vec<(String, Vec<usize>)> {
    let i = config.init_dim();
    let p = config.planes();
    let mut v = Vec::with_capacity(171);
    v.push(("conv0p1s1.kernel".into(), vec![125, 1, i]));
    bn_keys(&mut v, "bn0", i);
    let enc_in = [i, p[0], p[1], p[2]];
    for l in 0..4 {
        let c = enc_in[l];
        v.push((format!("conv{}p{}s2.kernel", l + 1, 1 << l), vec![8, c, c]));
        bn_keys(&mut v, &format!("bn{}", l + 1), c);
        block_keys(&mut v, &format!("block{}.0", l + 1), c, p[l]);
    }
    // Decoder: convtr{4..7}, bntr{4..7}, block{5..8}; skips p2, p1, p0, INIT_DIM.
    let skips = [p[2], p[1], p[0], i];
    let mut cin = p[3];
    for d in 0..4 {
        let ts = 16 >> d;
        v.push((
            format!("convtr{}p{}s2.kernel", d + 4, ts),
            vec![8, cin, p[4 + d]],
        ));
        bn_keys(&mut v, &format!("bntr{}", d + 4), p[4 + d]);
        block_keys(
            &mut v,
            &format!("block{}.0", d + 5),
            p[4 + d] + skips[d],
            p[4 + d],
        );
        cin = p[4 + d];
    }
    v.push(("final.kernel".into(), vec![p[7], config.out_dim()]));
    v.push(("final.bias".into(), vec![1, config.out_dim()]));
    v.push(("GeM_pool.p".into(), vec![1]));
    v
}

/// Whether a key belongs to a module that is built but never run.
fn is_unused(name: &str) -> bool {
    name.starts_with("convtr7p2s2.") || name.starts_with("bntr7.") || name.starts_with("block8.")
}

struct Loader {
    tensors: HashMap<String, Tensor>,
    varmap: VarMap,
}

impl Loader {
    fn var(&mut self, name: &str) -> Result<Var, NetError> {
        let t = self
            .tensors
            .remove(name)
            .ok_or_else(|| NetError::ConfigMismatch(format!("missing {name}")))?;
        let v = Var::from_tensor(&t.to_dtype(DType::F32)?.contiguous()?)?;
        self.varmap
            .data()
            .lock()
            .map_err(|_| NetError::ConfigMismatch("variable map poisoned".into()))?
            .insert(name.to_string(), v.clone());
        Ok(v)
    }

    fn buffer(&mut self, name: &str) -> Result<Var, NetError> {
        let t = self
            .tensors
            .remove(name)
            .ok_or_else(|| NetError::ConfigMismatch(format!("missing {name}")))?;
        Ok(Var::from_tensor(&t.to_dtype(DType::F32)?.contiguous()?)?)
    }

    fn conv(&mut self, name: &str) -> Result<SparseConv, NetError> {
        Ok(SparseConv {
            weight: self.var(&format!("{name}.kernel"))?,
        })
    }

    fn linear(&mut self, name: &str, bias: bool) -> Result<Linear, NetError> {
        Ok(Linear {
            weight: self.var(&format!("{name}.kernel"))?,
            bias: if bias {
                Some(self.var(&format!("{name}.bias"))?)
            } else {
                None
            },
        })
    }

    fn bn(&mut self, prefix: &str) -> Result<BatchNorm, NetError> {
        let tracked = self
            .tensors
            .remove(&format!("{prefix}.bn.num_batches_tracked"))
            .and_then(|t| t.to_dtype(DType::I64).ok()?.to_scalar::<i64>().ok())
            .unwrap_or(0);
        Ok(BatchNorm {
            weight: self.var(&format!("{prefix}.bn.weight"))?,
            bias: self.var(&format!("{prefix}.bn.bias"))?,
            running_mean: self.buffer(&format!("{prefix}.bn.running_mean"))?,
            running_var: self.buffer(&format!("{prefix}.bn.running_var"))?,
            num_batches_tracked: AtomicI64::new(tracked),
        })
    }

    fn ln(&mut self, name: &str) -> Result<LayerNorm, NetError> {
        Ok(LayerNorm {
            weight: self.var(&format!("{name}.weight"))?,
            bias: self.var(&format!("{name}.bias"))?,
        })
    }

    fn block(&mut self, prefix: &str, has_downsample: bool) -> Result<Block, NetError> {
        Ok(Block {
            conv: self.linear(&format!("{prefix}.conv"), false)?,
            norm: self.ln(&format!("{prefix}.norm"))?,
            pwconv1: self.conv(&format!("{prefix}.pwconv1"))?,
            norm1: self.ln(&format!("{prefix}.norm1"))?,
            pwconv2: self.conv(&format!("{prefix}.pwconv2"))?,
            norm2: self.ln(&format!("{prefix}.norm2"))?,
            downsample: if has_downsample {
                Some((
                    self.linear(&format!("{prefix}.downsample.0"), false)?,
                    self.bn(&format!("{prefix}.downsample.1"))?,
                ))
            } else {
                None
            },
        })
    }
}

fn arr<T, const N: usize>(v: Vec<T>) -> Result<[T; N], NetError> {
    v.try_into()
        .map_err(|_| NetError::ConfigMismatch("internal: wrong layer count".into()))
}

fn tensor_to_export(v: &Var) -> Tensor {
    v.as_tensor().detach()
}

impl MinkUNeXt {
    /// Builds the network from `(name, tensor)` pairs with the official key names. Every expected name must be
    /// present with the expected shape and no unknown name may appear (`num_batches_tracked` may be missing and
    /// its shape is not checked); all mismatches are listed in one [`NetError::ConfigMismatch`].
    pub fn from_state_dict(
        config: MinkConfig,
        entries: Vec<(String, Tensor)>,
    ) -> Result<Self, NetError> {
        let expected = expected_state_dict(config);
        let want: HashMap<&str, &[usize]> = expected
            .iter()
            .map(|(k, s)| (k.as_str(), s.as_slice()))
            .collect();
        let mut problems = Vec::new();
        let mut tensors = HashMap::with_capacity(entries.len());
        for (name, t) in entries {
            match want.get(name.as_str()) {
                None => problems.push(format!("unexpected key {name} {:?}", t.dims())),
                Some(shape) => {
                    if !name.ends_with("num_batches_tracked") && t.dims() != *shape {
                        problems.push(format!(
                            "{name}: shape {:?}, expected {:?}",
                            t.dims(),
                            shape
                        ));
                    }
                    if tensors.insert(name.clone(), t).is_some() {
                        problems.push(format!("duplicate key {name}"));
                    }
                }
            }
        }
        for (name, shape) in &expected {
            if !tensors.contains_key(name) && !name.ends_with("num_batches_tracked") {
                problems.push(format!("missing {name} {shape:?}"));
            }
        }
        if !problems.is_empty() {
            return Err(NetError::ConfigMismatch(format!(
                "{} problem(s) for config `{config}`: {}",
                problems.len(),
                problems.join("; ")
            )));
        }
        let mut unused: Vec<(String, Var)> = Vec::new();
        for (name, _) in &expected {
            if is_unused(name)
                && let Some(t) = tensors.remove(name)
            {
                unused.push((name.clone(), Var::from_tensor(&t)?));
            }
        }
        let mut l = Loader {
            tensors,
            varmap: VarMap::new(),
        };
        let conv0p1s1 = l.conv("conv0p1s1")?;
        let bn0 = l.bn("bn0")?;
        let mut down = Vec::new();
        let mut down_bn = Vec::new();
        let mut enc = Vec::new();
        for i in 0..4 {
            down.push(l.conv(&format!("conv{}p{}s2", i + 1, 1 << i))?);
            down_bn.push(l.bn(&format!("bn{}", i + 1))?);
            enc.push(l.block(&format!("block{}.0", i + 1), i > 0)?);
        }
        let mut up = Vec::new();
        let mut up_bn = Vec::new();
        let mut dec = Vec::new();
        for d in 0..3 {
            up.push(l.conv(&format!("convtr{}p{}s2", d + 4, 16 >> d))?);
            up_bn.push(l.bn(&format!("bntr{}", d + 4))?);
            dec.push(l.block(&format!("block{}.0", d + 5), true)?);
        }
        let final_conv = l.linear("final", true)?;
        let gem_p = l.var("GeM_pool.p")?;
        Ok(Self {
            config,
            conv0p1s1,
            bn0,
            down: arr(down)?,
            down_bn: arr(down_bn)?,
            enc: arr(enc)?,
            up: arr(up)?,
            up_bn: arr(up_bn)?,
            dec: arr(dec)?,
            final_conv,
            gem_p,
            unused,
            varmap: l.varmap,
        })
    }

    /// Freshly initialised weights as the reference: Kaiming-normal (fan_out, ReLU gain, torch's fan formula) for
    /// regular convolutions including 1×1 ones, MinkowskiEngine's uniform reset (±1/√(Cout·K)) for transposed
    /// convolutions and ±1/√Cin for the final bias, BN 1/0 with running stats 0/1, LN 1/0, GeM p = 3.
    pub fn init(config: MinkConfig, seed: u64) -> Result<Self, NetError> {
        Self::from_state_dict(config, init_state_dict(config, seed)?)
    }

    /// The trainable parameters (for `candle_nn::AdamW`); BN running statistics are not included.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// The BatchNorm layers with their state_dict prefixes, in module order.
    fn batch_norms(&self) -> Vec<(String, &BatchNorm)> {
        let mut bns: Vec<(String, &BatchNorm)> = vec![("bn0".into(), &self.bn0)];
        for i in 0..4 {
            bns.push((format!("bn{}", i + 1), &self.down_bn[i]));
            if let Some((_, bn)) = &self.enc[i].downsample {
                bns.push((format!("block{}.0.downsample.1", i + 1), bn));
            }
        }
        for d in 0..3 {
            bns.push((format!("bntr{}", d + 4), &self.up_bn[d]));
            if let Some((_, bn)) = &self.dec[d].downsample {
                bns.push((format!("block{}.0.downsample.1", d + 5), bn));
            }
        }
        bns
    }

    /// The BatchNorm running statistics (mean, variance, batches tracked) of every BatchNorm, in module order.
    pub fn batch_norm_state(&self) -> Result<Vec<(Tensor, Tensor, i64)>, NetError> {
        self.batch_norms()
            .iter()
            .map(|(_, bn)| {
                Ok((
                    bn.running_mean.as_tensor().copy()?,
                    bn.running_var.as_tensor().copy()?,
                    bn.num_batches_tracked
                        .load(std::sync::atomic::Ordering::Relaxed),
                ))
            })
            .collect()
    }

    /// Puts back running statistics taken by [`Self::batch_norm_state`] (a forward pass that must not count,
    /// such as the first stage of multi-staged backpropagation, leaves no trace).
    pub fn restore_batch_norm_state(
        &self,
        state: &[(Tensor, Tensor, i64)],
    ) -> Result<(), NetError> {
        let bns = self.batch_norms();
        if bns.len() != state.len() {
            return Err(NetError::ConfigMismatch(format!(
                "{} BatchNorm states for {} BatchNorms",
                state.len(),
                bns.len()
            )));
        }
        for ((_, bn), (m, v, n)) in bns.iter().zip(state) {
            bn.running_mean.set(m)?;
            bn.running_var.set(v)?;
            bn.num_batches_tracked
                .store(*n, std::sync::atomic::Ordering::Relaxed);
        }
        Ok(())
    }

    /// Makes this network a copy of `from` (same configuration): every trainable tensor and every BatchNorm
    /// running statistic, so that a resumed run continues with the state it was checkpointed in.
    pub fn copy_from(&self, from: &MinkUNeXt) -> Result<(), NetError> {
        if std::ptr::eq(self, from) {
            // Nothing to copy, and locking the same variable map twice would deadlock.
            return Ok(());
        }
        if from.config != self.config {
            return Err(NetError::ConfigMismatch(format!(
                "cannot copy a {:?} network into a {:?} one",
                from.config, self.config
            )));
        }
        {
            let poisoned = || NetError::ConfigMismatch("variable map poisoned".into());
            let src = from.varmap.data().lock().map_err(|_| poisoned())?;
            let dst = self.varmap.data().lock().map_err(|_| poisoned())?;
            for (k, v) in dst.iter() {
                let s = src
                    .get(k)
                    .ok_or_else(|| NetError::ConfigMismatch(format!("source lacks {k}")))?;
                v.set(s.as_tensor())?;
            }
        }
        for ((kd, d), (ks, s)) in self.unused.iter().zip(&from.unused) {
            if kd != ks {
                return Err(NetError::ConfigMismatch(format!(
                    "unused tensors differ: {kd} vs {ks}"
                )));
            }
            d.set(s.as_tensor())?;
        }
        for ((_, d), (_, s)) in self.batch_norms().into_iter().zip(from.batch_norms()) {
            d.running_mean.set(s.running_mean.as_tensor())?;
            d.running_var.set(s.running_var.as_tensor())?;
            d.num_batches_tracked.store(
                s.num_batches_tracked
                    .load(std::sync::atomic::Ordering::Relaxed),
                std::sync::atomic::Ordering::Relaxed,
            );
        }
        Ok(())
    }

    /// Every state_dict entry with its official name (171 entries), for saving.
    pub fn state_dict(&self) -> Result<Vec<(String, Tensor)>, NetError> {
        let vars = self
            .varmap
            .data()
            .lock()
            .map_err(|_| NetError::ConfigMismatch("variable map poisoned".into()))?
            .clone();
        let mut buffers: HashMap<String, Tensor> = HashMap::new();
        for (p, bn) in self.batch_norms() {
            buffers.insert(
                format!("{p}.bn.running_mean"),
                tensor_to_export(&bn.running_mean),
            );
            buffers.insert(
                format!("{p}.bn.running_var"),
                tensor_to_export(&bn.running_var),
            );
            let n = bn
                .num_batches_tracked
                .load(std::sync::atomic::Ordering::Relaxed);
            buffers.insert(
                format!("{p}.bn.num_batches_tracked"),
                Tensor::new(n, &Device::Cpu)?,
            );
        }
        let unused: HashMap<&str, &Tensor> = self
            .unused
            .iter()
            .map(|(k, v)| (k.as_str(), v.as_tensor()))
            .collect();
        let mut out = Vec::with_capacity(171);
        for (name, _) in expected_state_dict(self.config) {
            let t = if let Some(v) = vars.get(&name) {
                tensor_to_export(v)
            } else if let Some(t) = buffers.remove(&name) {
                t
            } else if let Some(t) = unused.get(name.as_str()) {
                (*t).clone()
            } else {
                return Err(NetError::ConfigMismatch(format!(
                    "internal: no tensor for {name}"
                )));
            };
            out.push((name, t));
        }
        Ok(out)
    }

    /// Descriptors `[B, out_dim]` of a batch.
    pub fn forward(&self, input: &SparseInput, mode: Mode) -> Result<Tensor, NetError> {
        match self.run(input, mode, None)? {
            Output::Descriptor(t) => Ok(t),
            Output::Layer { .. } => Err(NetError::ConfigMismatch(
                "internal: forward stopped early".into(),
            )),
        }
    }

    /// The output of the named layer (see [`LAYERS`]) and its level, computing only as far as that layer.
    pub fn forward_until(
        &self,
        input: &SparseInput,
        layer: &str,
        mode: Mode,
    ) -> Result<Output, NetError> {
        if !LAYERS.iter().any(|(n, _)| *n == layer) {
            return Err(NetError::UnknownLayer {
                name: layer.to_string(),
                known: LAYERS
                    .iter()
                    .map(|(n, _)| *n)
                    .collect::<Vec<_>>()
                    .join(", "),
            });
        }
        self.run(input, mode, Some(layer))
    }

    fn run(&self, input: &SparseInput, mode: Mode, stop: Option<&str>) -> Result<Output, NetError> {
        let py = &input.pyramid;
        macro_rules! tap {
            ($name:expr, $level:expr, $t:expr) => {
                if stop == Some($name) {
                    return Ok(Output::Layer {
                        level: $level,
                        features: $t,
                    });
                }
            };
        }
        let relu_names = ["relu2", "relu3", "relu4", "relu5"];
        let x = self.conv0p1s1.forward(&input.features, &py.stem, mode)?;
        tap!("conv0p1s1", 0, x);
        let x = self.bn0.forward(&x, mode)?;
        tap!("bn0", 0, x);
        let mut x = x.relu()?;
        tap!("relu1", 0, x);
        let mut skips = Vec::with_capacity(4);
        for l in 0..4 {
            let lvl = l + 1;
            let y = self.down[l].forward(&x, &py.down[l], mode)?;
            tap!(LAYERS[3 + 4 * l].0, lvl, y);
            let y = self.down_bn[l].forward(&y, mode)?;
            tap!(LAYERS[4 + 4 * l].0, lvl, y);
            let y = y.relu()?;
            tap!(relu_names[l], lvl, y);
            x = self.enc[l].forward(&y, &py.k3[lvl], mode)?;
            tap!(LAYERS[6 + 4 * l].0, lvl, x);
            if l < 3 {
                skips.push(x.clone());
            }
        }
        let relu_dec = ["relu6", "relu7", "relu8"];
        for d in 0..3 {
            let lvl = 3 - d;
            let y = self.up[d].forward(&x, &py.up[lvl], mode)?;
            tap!(LAYERS[19 + 4 * d].0, lvl, y);
            let y = self.up_bn[d].forward(&y, mode)?;
            tap!(LAYERS[20 + 4 * d].0, lvl, y);
            let y = y.relu()?;
            tap!(relu_dec[d], lvl, y);
            let cat = concat(&y, &skips[2 - d])?;
            x = self.dec[d].forward(&cat, &py.k3[lvl], mode)?;
            tap!(LAYERS[22 + 4 * d].0, lvl, x);
        }
        let f = self.final_conv.forward(&x, mode)?;
        tap!("final", 1, f.clone());
        tap!("gem_input", 1, f.clone());
        let segments = py.levels[1].batch_counts(input.batch_size);
        if segments.contains(&0) {
            return Err(NetError::EmptyCloud);
        }
        let p = super::layers::param(&self.gem_p, mode);
        let d = gem(&f, &p, &segments)?;
        Ok(Output::Descriptor(d))
    }
}

/// A seeded initial state dict (see [`MinkUNeXt::init`]).
pub fn init_state_dict(config: MinkConfig, seed: u64) -> Result<Vec<(String, Tensor)>, NetError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let dev = Device::Cpu;
    let mut out = Vec::with_capacity(171);
    for (name, shape) in expected_state_dict(config) {
        let n: usize = shape.iter().product();
        let values: Vec<f32> = if name.ends_with("num_batches_tracked") {
            out.push((name, Tensor::new(0i64, &dev)?));
            continue;
        } else if name.ends_with(".kernel") && name.starts_with("convtr") {
            // ME reset_parameters for transposed convs: n = out_channels · kernel_volume.
            let stdv = 1.0 / ((shape[2] * shape[0]) as f32).sqrt();
            let u = Uniform::new_inclusive(-stdv, stdv)
                .map_err(|e| NetError::BadParameter(e.to_string()))?;
            (0..n).map(|_| u.sample(&mut rng)).collect()
        } else if name.ends_with(".kernel") {
            // torch kaiming_normal_(mode="fan_out", nonlinearity="relu"): fan_out = size(0) · prod(size[2:]).
            let fan_out = shape[0] * shape[2..].iter().product::<usize>();
            let std = (2.0f32).sqrt() / (fan_out as f32).sqrt();
            let g = Normal::new(0.0, std).map_err(|e| NetError::BadParameter(e.to_string()))?;
            (0..n).map(|_| g.sample(&mut rng)).collect()
        } else if name == "final.bias" {
            let cin = config.planes()[7];
            let stdv = 1.0 / (cin as f32).sqrt();
            let u = Uniform::new_inclusive(-stdv, stdv)
                .map_err(|e| NetError::BadParameter(e.to_string()))?;
            (0..n).map(|_| u.sample(&mut rng)).collect()
        } else if name == "GeM_pool.p" {
            vec![3.0]
        } else if name.ends_with("running_var") || name.ends_with(".weight") {
            vec![1.0; n]
        } else {
            vec![0.0; n]
        };
        let t = Tensor::from_vec(values, shape.as_slice(), &dev)?;
        out.push((name, t));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_dict_has_171_entries_and_paper_parameter_count() {
        for c in MinkConfig::ALL {
            let sd = expected_state_dict(c);
            assert_eq!(sd.len(), 171, "{c}");
        }
        let sd = expected_state_dict(MinkConfig::Paper);
        let params: usize = sd
            .iter()
            .filter(|(k, _)| !k.contains("running_") && !k.ends_with("num_batches_tracked"))
            .map(|(_, s)| s.iter().product::<usize>())
            .sum();
        assert_eq!(params, 43_477_473);
        let used: usize = sd
            .iter()
            .filter(|(k, _)| {
                !is_unused(k) && !k.contains("running_") && !k.ends_with("num_batches_tracked")
            })
            .map(|(_, s)| s.iter().product::<usize>())
            .sum();
        assert_eq!(used, 39_764_449);
        let get = |k: &str| {
            sd.iter()
                .find(|(n, _)| n == k)
                .map(|(_, s)| s.clone())
                .unwrap()
        };
        assert_eq!(get("block5.0.conv.kernel"), vec![320, 192]);
        assert_eq!(get("block8.0.downsample.0.kernel"), vec![160, 128]);
        assert_eq!(get("convtr7p2s2.kernel"), vec![8, 128, 128]);
        assert_eq!(get("bn0.bn.num_batches_tracked"), Vec::<usize>::new());
    }

    #[test]
    fn importer_lists_every_mismatch() {
        let mut sd = init_state_dict(MinkConfig::Tiny, 1).unwrap();
        sd.retain(|(k, _)| k != "bn0.bn.weight" && k != "final.bias");
        sd.push((
            "bogus.weight".into(),
            Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
        ));
        let i = sd
            .iter()
            .position(|(k, _)| k == "block1.0.conv.kernel")
            .unwrap();
        sd[i].1 = Tensor::zeros((9, 8), DType::F32, &Device::Cpu).unwrap();
        let err = MinkUNeXt::from_state_dict(MinkConfig::Tiny, sd)
            .unwrap_err()
            .to_string();
        assert!(err.contains("4 problem"), "{err}");
        for needle in [
            "missing bn0.bn.weight",
            "missing final.bias",
            "unexpected key bogus.weight",
            "block1.0.conv.kernel: shape [9, 8]",
        ] {
            assert!(err.contains(needle), "{needle} not in {err}");
        }
        // Tiny weights for the paper architecture: every shape is reported.
        let err = MinkUNeXt::from_state_dict(
            MinkConfig::Paper,
            init_state_dict(MinkConfig::Tiny, 1).unwrap(),
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("problem(s) for config `paper`"));
    }

    #[test]
    fn state_dict_round_trips() {
        let m = MinkUNeXt::init(MinkConfig::Tiny, 3).unwrap();
        let sd = m.state_dict().unwrap();
        assert_eq!(sd.len(), 171);
        let m2 = MinkUNeXt::from_state_dict(MinkConfig::Tiny, sd).unwrap();
        let a = m
            .final_conv
            .weight
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let b = m2
            .final_conv
            .weight
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(a, b);
        // 123 parameter tensors minus the 15 of convtr7p2s2, bntr7 and block8.0.
        assert_eq!(m.varmap().all_vars().len(), 108);
    }
}
