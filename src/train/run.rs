//! One training run's state and its steps: the optimiser, the hard-negative index, the cross-batch memory and
//! the place proxies, driven epoch by epoch by [`super::trainer::train_sites`].
//!
//! A step is: choose the batch (at random, or chained through the index's hardest negatives), augment and
//! quantise it, take the gradient of the ranking loss, either with one graph for the whole batch or by
//! multi-staged backpropagation over chunks ([`super::multistage`]), and step the optimiser. The batch's
//! embeddings overwrite its rows of the index, so the index keeps up with the weights between refreshes.

use super::TrainError;
use super::loss::{SmoothApParams, batch_hard_triplet_against, truncated_smooth_ap_against};
use super::memory::CrossBatchMemory;
use super::miner::HardNegativeMiner;
use super::multistage::multi_staged_grads;
use super::optim::{AdamW, AdamWParams, LrSchedule};
use super::proxies::{PlaceProxies, proxy_nca};
use super::recall::{RecallReport, recall_euclidean};
use super::sampler::{BatchSampler, batches as epoch_batches, mined_batch};
use super::trainer::{
    EpochRecord, LossKind, Prepared, RunPaths, StepTimes, TrainOptions, batch_input,
    describe_cached,
};
use crate::net::infer::FastNet;
use crate::net::minkunext::{MinkUNeXt, Mode};
use crate::net::preprocess::GlobalPreprocess;
use crate::net::weights;
use candle_core::Tensor;
use candle_core::backprop::GradStore;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

type ProxyState = (PlaceProxies, AdamW, f64);

/// The mutable state of a run.
pub(crate) struct Run<'a> {
    model: &'a MinkUNeXt,
    pre: &'a GlobalPreprocess,
    prep: &'a Prepared,
    opts: &'a TrainOptions,
    opt: AdamW,
    proxies: Option<ProxyState>,
    memory: CrossBatchMemory,
    miner: HardNegativeMiner,
    schedule: LrSchedule,
    batches_per_epoch: usize,
    /// The latest validation.
    pub(crate) last_val: RecallReport,
}

/// A batch's loss value, parameter gradients and (detached) embeddings.
type Gradients = (f64, GradStore, Tensor);

impl<'a> Run<'a> {
    /// A fresh run over `prep` (the optimiser with zero moments, an empty index).
    pub(crate) fn new(
        model: &'a MinkUNeXt,
        pre: &'a GlobalPreprocess,
        prep: &'a Prepared,
        opts: &'a TrainOptions,
    ) -> Result<Self, TrainError> {
        check_options(opts)?;
        let vars: Vec<(String, candle_core::Var)> = {
            let data = model
                .varmap()
                .data()
                .lock()
                .map_err(|_| TrainError::Data("poisoned var map".into()))?;
            let mut v: Vec<_> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v
        };
        let opt = AdamW::new(vars, opts.adam)?;
        let proxies = proxy_state(opts, prep, model)?;
        let n = epoch_batches(
            opts.sampler,
            &prep.tuples,
            &prep.set.xy,
            &prep.set.drive,
            opts.batch_size,
            opts.seed,
        )
        .len();
        let batches_per_epoch = if opts.max_batches_per_epoch > 0 {
            n.min(opts.max_batches_per_epoch)
        } else {
            n
        };
        Ok(Self {
            model,
            pre,
            prep,
            opts,
            opt,
            proxies,
            memory: CrossBatchMemory::new(opts.memory, model.config.out_dim()),
            miner: HardNegativeMiner::new(model.config.out_dim()),
            schedule: LrSchedule::WarmupCosine {
                warmup_steps: opts.warmup_steps,
                total_steps: batches_per_epoch * opts.epochs,
                final_frac: 0.05,
            },
            batches_per_epoch,
            last_val: RecallReport {
                recall_at_1: 0.0,
                recall_at_1pct: 0.0,
                queries: 0,
                skipped_no_positive: 0,
                top_k_1pct: 0,
                median_wrong_top1_m: None,
            },
        })
    }

    /// Restores the checkpoint beside `paths` (weights, optimiser moments, proxies); returns its history.
    pub(crate) fn resume(&mut self, paths: &RunPaths) -> Result<Vec<EpochRecord>, TrainError> {
        let (ck, _) = weights::load(&paths.checkpoint, self.model.config)
            .map_err(|e| TrainError::Data(e.to_string()))?;
        self.model
            .copy_from(&ck)
            .map_err(|e| TrainError::Data(format!("checkpoint: {e}")))?;
        self.opt.load_state(&paths.optimizer)?;
        let text = std::fs::read_to_string(&paths.history)
            .map_err(|e| TrainError::Data(format!("{}: {e}", paths.history.display())))?;
        let history: Vec<EpochRecord> =
            serde_json::from_str(&text).map_err(|e| TrainError::Data(format!("history: {e}")))?;
        if let Some((pp, popt, _)) = self.proxies.as_mut() {
            pp.load(&paths.proxies)?;
            popt.load_state(&paths.proxy_optimizer)?;
        }
        Ok(history)
    }

    /// Epoch 0: the initial network with its BatchNorm statistics estimated, validated.
    pub(crate) fn baseline(&mut self) -> Result<EpochRecord, TrainError> {
        let t = Instant::now();
        self.estimate_batch_norm()?;
        self.refresh_index(1.0, 0)?;
        self.last_val = self.validate()?;
        Ok(EpochRecord {
            epoch: 0,
            loss: f64::NAN,
            recall_at_1: self.last_val.recall_at_1,
            recall_at_1pct: self.last_val.recall_at_1pct,
            lr: 0.0,
            seconds: t.elapsed().as_secs_f64(),
            time: StepTimes::default(),
        })
    }

    /// Trains one epoch, then refreshes the index (the validation database fully, the rest by
    /// `refresh_share`) and validates. `on_batch(epoch, batch, batches, loss)` reports progress.
    pub(crate) fn epoch(
        &mut self,
        epoch: usize,
        on_batch: &mut impl FnMut(usize, usize, usize, f64),
    ) -> Result<EpochRecord, TrainError> {
        let t0 = Instant::now();
        let mut times = StepTimes::default();
        // A resumed run computes the index from the checkpoint's weights, so it mines alike.
        if self.miner.is_empty() {
            let t = Instant::now();
            self.refresh_index(1.0, epoch as u64)?;
            times.mine += t.elapsed().as_secs_f64();
        }
        let mut batches = epoch_batches(
            self.opts.sampler,
            &self.prep.tuples,
            &self.prep.set.xy,
            &self.prep.set.drive,
            self.opts.batch_size,
            self.opts.seed ^ (epoch as u64 * 0x9E37),
        );
        batches.truncate(self.batches_per_epoch);
        let (mut loss_sum, mut loss_n) = (0.0, 0usize);
        let mut lr = self.opts.adam.lr;
        let n_batches = batches.len();
        for (bi, random_batch) in batches.into_iter().enumerate() {
            let step_seed = self.opts.seed ^ ((epoch as u64) << 40) ^ ((bi as u64) << 20);
            let batch = self.next_batch(bi, random_batch, step_seed, &mut times)?;
            let Some(value) = self.step(&batch, step_seed, &mut times, &mut lr)? else {
                continue;
            };
            loss_sum += value;
            loss_n += 1;
            on_batch(epoch, bi + 1, n_batches, value);
        }
        let t = Instant::now();
        self.refresh_index(self.opts.refresh_share, epoch as u64)?;
        self.last_val = self.validate()?;
        times.validate += t.elapsed().as_secs_f64();
        Ok(EpochRecord {
            epoch,
            loss: if loss_n > 0 {
                loss_sum / loss_n as f64
            } else {
                f64::NAN
            },
            recall_at_1: self.last_val.recall_at_1,
            recall_at_1pct: self.last_val.recall_at_1pct,
            lr,
            seconds: t0.elapsed().as_secs_f64(),
            time: times,
        })
    }

    /// Writes the checkpoint: weights, optimiser moments, proxies and `history`.
    pub(crate) fn save_checkpoint(
        &self,
        paths: &RunPaths,
        history: &[EpochRecord],
        name: &str,
    ) -> Result<(), TrainError> {
        let epoch = history.last().map_or(0, |h| h.epoch);
        let provenance = format!("training epoch {epoch}/{} ({name})", self.opts.epochs);
        weights::save_oriented(
            self.model,
            &paths.checkpoint,
            name,
            &provenance,
            self.opts.orientation,
        )
        .map_err(|e| TrainError::Data(e.to_string()))?;
        self.opt.save_state(&paths.optimizer)?;
        if let Some((pp, popt, _)) = self.proxies.as_ref() {
            pp.save(&paths.proxies)?;
            popt.save_state(&paths.proxy_optimizer)?;
        }
        let json =
            serde_json::to_string_pretty(history).map_err(|e| TrainError::Data(e.to_string()))?;
        std::fs::write(&paths.history, json)
            .map_err(|e| TrainError::Data(format!("{}: {e}", paths.history.display())))
    }

    /// The scans of batch `bi`: the sampler's `random_batch`, or, for the mined sampler, a batch chained
    /// through the current hardest negatives (after a full index refresh every `mine_every` steps).
    fn next_batch(
        &mut self,
        bi: usize,
        random_batch: Vec<usize>,
        step_seed: u64,
        times: &mut StepTimes,
    ) -> Result<Vec<usize>, TrainError> {
        let BatchSampler::Mined { top, share } = self.opts.sampler else {
            return Ok(random_batch);
        };
        if self.opts.mine_every > 0 && bi > 0 && bi.is_multiple_of(self.opts.mine_every) {
            let t = Instant::now();
            self.refresh_index(1.0, step_seed)?;
            times.mine += t.elapsed().as_secs_f64();
        }
        let mut rng = ChaCha8Rng::seed_from_u64(step_seed ^ 0x5EED);
        Ok(mined_batch(
            &self.prep.tuples,
            &self.prep.set.drive,
            &self.miner,
            self.opts.batch_size,
            top,
            share,
            &mut rng,
        ))
    }

    /// One optimiser step on `batch`; `None` when the batch has no valid tuple. Sets `lr` to the rate used.
    fn step(
        &mut self,
        batch: &[usize],
        step_seed: u64,
        times: &mut StepTimes,
        lr: &mut f64,
    ) -> Result<Option<f64>, TrainError> {
        let Some((value, grads, emb)) = self.gradients(batch, step_seed, times)? else {
            return Ok(None);
        };
        let t = Instant::now();
        self.memory.push(batch, &emb)?;
        if matches!(self.opts.sampler, BatchSampler::Mined { .. }) {
            let rows: Vec<f32> = emb
                .to_dtype(candle_core::DType::F32)?
                .flatten_all()?
                .to_vec1()?;
            self.miner.set_rows(batch, &rows)?;
        }
        *lr = self.schedule.rate(self.opts.adam.lr, self.opt.step);
        self.opt.step(&grads, *lr)?;
        if let Some((_, popt, mult)) = self.proxies.as_mut() {
            popt.step(&grads, *lr * *mult)?;
        }
        times.step += t.elapsed().as_secs_f64();
        times.samples += batch.len();
        Ok(Some(value))
    }

    /// The loss and gradients of `batch`, with one graph (`stage_chunk` 0 or a batch no larger than it) or
    /// multi-staged over chunks of `stage_chunk` scans. `None` when the batch has no valid tuple.
    fn gradients(
        &mut self,
        batch: &[usize],
        step_seed: u64,
        times: &mut StepTimes,
    ) -> Result<Option<Gradients>, TrainError> {
        let chunk = self.opts.stage_chunk;
        let t = Instant::now();
        if chunk == 0 || batch.len() <= chunk {
            let input = batch_input(
                self.pre,
                &self.prep.cache,
                batch,
                &self.opts.augment,
                step_seed,
            )?;
            times.augment_voxelize += t.elapsed().as_secs_f64();
            let t = Instant::now();
            let emb = self
                .model
                .forward(&input, Mode::Train)
                .map_err(|e| TrainError::Data(e.to_string()))?;
            times.forward += t.elapsed().as_secs_f64();
            let t = Instant::now();
            let loss = match self.batch_loss(batch, &emb) {
                Ok(l) => l,
                Err(TrainError::NoValidTuples) => return Ok(None),
                Err(e) => return Err(e),
            };
            let value = loss.to_scalar::<f32>()? as f64;
            let grads = loss.backward()?;
            times.backward += t.elapsed().as_secs_f64();
            return Ok(Some((value, grads, emb.detach())));
        }
        let inputs = batch
            .chunks(chunk)
            .enumerate()
            .map(|(ci, scans)| {
                batch_input(
                    self.pre,
                    &self.prep.cache,
                    scans,
                    &self.opts.augment,
                    step_seed ^ ((ci as u64 + 1) << 10),
                )
            })
            .collect::<Result<Vec<_>, _>>()?;
        times.augment_voxelize += t.elapsed().as_secs_f64();
        // The three stages (two forward passes, one backward) are counted as backward.
        let t = Instant::now();
        let (kind, memory, tuples) = (self.opts.loss, &self.memory, &self.prep.tuples);
        let staged = multi_staged_grads(self.model, &inputs, |emb| {
            let (keys, pos, neg) = memory.keys_and_masks(batch, emb, tuples)?;
            in_batch_loss(kind, emb, &keys, &pos, &neg)
        });
        times.backward += t.elapsed().as_secs_f64();
        match staged {
            Ok(g) => Ok(Some(g)),
            Err(TrainError::NoValidTuples) => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// The single-graph loss of `batch`: against the place proxies, or ranked in the batch (and memory).
    fn batch_loss(&mut self, batch: &[usize], emb: &Tensor) -> Result<Tensor, TrainError> {
        match (self.opts.loss, self.proxies.as_mut()) {
            (LossKind::Proxy { temperature, .. }, Some((pp, _, _))) => {
                pp.seed(batch, emb)?;
                let (pos, neg) = pp.masks(batch);
                proxy_nca(emb, pp.weights.as_tensor(), &pos, &neg, temperature)
            }
            (kind, _) => {
                let (keys, pos, neg) = self.memory.keys_and_masks(batch, emb, &self.prep.tuples)?;
                in_batch_loss(kind, emb, &keys, &pos, &neg)
            }
        }
    }

    /// Estimates the BatchNorm running statistics with `estimate_bn_batches` training-mode forward passes
    /// over random pair batches (augmented as in training); no weight changes.
    fn estimate_batch_norm(&self) -> Result<(), TrainError> {
        let opts = self.opts;
        if opts.estimate_bn_batches == 0 {
            return Ok(());
        }
        let mut batches = Vec::new();
        let mut round = 0u64;
        while batches.len() < opts.estimate_bn_batches && round < 64 {
            let more = epoch_batches(
                BatchSampler::Random,
                &self.prep.tuples,
                &self.prep.set.xy,
                &self.prep.set.drive,
                if opts.stage_chunk > 0 {
                    opts.batch_size.min(opts.stage_chunk)
                } else {
                    opts.batch_size
                },
                opts.seed ^ 0xB47C ^ (round << 32),
            );
            if more.is_empty() {
                break;
            }
            batches.extend(more);
            round += 1;
        }
        for (k, batch) in batches.iter().take(opts.estimate_bn_batches).enumerate() {
            let input = batch_input(
                self.pre,
                &self.prep.cache,
                batch,
                &opts.augment,
                opts.seed ^ 0xB47C ^ k as u64,
            )?;
            self.model
                .forward(&input, Mode::Train)
                .map_err(|e| TrainError::Data(e.to_string()))?;
        }
        Ok(())
    }

    /// Recomputes index rows with the current weights (a forward pass with no graph): every row when the
    /// index is empty or `share` ≥ 1, else the validation database and a `share` of the other scans, drawn
    /// with `seed`.
    fn refresh_index(&mut self, share: f64, seed: u64) -> Result<(), TrainError> {
        let net = FastNet::new(self.model).map_err(|e| TrainError::Data(e.to_string()))?;
        let n = self.prep.set.len();
        if self.miner.is_empty() || share >= 1.0 {
            let all: Vec<usize> = (0..n).collect();
            let emb = describe_cached(&net, self.pre, &self.prep.cache, &all, &[0.0])?;
            self.miner.refresh(emb, self.opt.step);
            return Ok(());
        }
        let mut in_db = vec![false; n];
        for &k in &self.prep.db {
            in_db[k] = true;
        }
        let mut others: Vec<usize> = (0..n).filter(|&k| !in_db[k]).collect();
        others.shuffle(&mut ChaCha8Rng::seed_from_u64(seed ^ 0x1DE7));
        others.truncate((others.len() as f64 * share.max(0.0)).round() as usize);
        let mut rows = self.prep.db.clone();
        rows.extend(others);
        let emb = describe_cached(&net, self.pre, &self.prep.cache, &rows, &[0.0])?;
        self.miner.set_rows(&rows, &emb)?;
        self.miner.refreshed_at = self.opt.step;
        Ok(())
    }

    /// Validation recall: the target site's training scans (from the current index) as the database, the
    /// validation queries turned by the orientation's query yaws.
    fn validate(&self) -> Result<RecallReport, TrainError> {
        let net = FastNet::new(self.model).map_err(|e| TrainError::Data(e.to_string()))?;
        let dim = self.model.config.out_dim();
        let prep = self.prep;
        let d: Vec<f32> = prep
            .db
            .iter()
            .flat_map(|&k| self.miner.row(k).iter().copied())
            .collect();
        let db_xy: Vec<[f64; 2]> = prep.db.iter().map(|&k| prep.set.xy[k]).collect();
        let all: Vec<usize> = (0..prep.queries.len()).collect();
        let q = describe_cached(
            &net,
            self.pre,
            &prep.query_cache,
            &all,
            &self.opts.orientation.query_yaws(),
        )?;
        Ok(recall_euclidean(
            &d,
            &db_xy,
            &q,
            &prep.queries.xy,
            dim,
            self.opts.radii.pos_radius,
        ))
    }
}

/// The options a run cannot start with, as an error naming them.
fn check_options(opts: &TrainOptions) -> Result<(), TrainError> {
    if !(opts.refresh_share > 0.0 && opts.refresh_share <= 1.0) {
        return Err(TrainError::Data(format!(
            "the index refresh share must lie in (0, 1], got {}",
            opts.refresh_share
        )));
    }
    if opts.stage_chunk > 0 && matches!(opts.loss, LossKind::Proxy { .. }) {
        return Err(TrainError::Data(
            "multi-staged backpropagation ranks the batch; the proxy loss needs one graph (stage chunk 0)"
                .into(),
        ));
    }
    Ok(())
}

/// The place proxies and their optimiser, for the proxy loss.
fn proxy_state(
    opts: &TrainOptions,
    prep: &Prepared,
    model: &MinkUNeXt,
) -> Result<Option<ProxyState>, TrainError> {
    let LossKind::Proxy {
        spacing_m, lr_mult, ..
    } = opts.loss
    else {
        return Ok(None);
    };
    if !(lr_mult.is_finite() && lr_mult > 0.0) {
        return Err(TrainError::Data(format!(
            "proxy learning-rate multiple must be positive, got {lr_mult}"
        )));
    }
    let pp = PlaceProxies::build(&prep.set.xy, opts.radii, spacing_m, model.config.out_dim())?;
    let popt = AdamW::new(
        vec![("proxies".into(), pp.weights.clone())],
        AdamWParams {
            weight_decay: 0.0,
            ..opts.adam
        },
    )?;
    Ok(Some((pp, popt, lr_mult)))
}

/// The loss of a batch ranked among `keys` (itself, then any remembered embeddings).
fn in_batch_loss(
    kind: LossKind,
    emb: &Tensor,
    keys: &Tensor,
    pos: &[bool],
    neg: &[bool],
) -> Result<Tensor, TrainError> {
    match kind {
        LossKind::SmoothAp {
            tau,
            positives_per_query,
        } => truncated_smooth_ap_against(
            emb,
            keys,
            pos,
            neg,
            &SmoothApParams {
                tau,
                positives_per_query,
            },
        ),
        LossKind::Triplet { margin } => batch_hard_triplet_against(emb, keys, pos, neg, margin),
        LossKind::Proxy { .. } => Err(TrainError::Data(
            "the proxy loss ranks against place proxies, not the batch".into(),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_a_run_cannot_use_are_named() {
        assert!(check_options(&TrainOptions::default()).is_ok());
        for share in [0.0, -0.5, 1.5, f64::NAN] {
            let opts = TrainOptions {
                refresh_share: share,
                ..TrainOptions::default()
            };
            let err = check_options(&opts).unwrap_err().to_string();
            assert!(err.contains("refresh share"), "{err}");
        }
        let opts = TrainOptions {
            stage_chunk: 8,
            loss: LossKind::Proxy {
                temperature: 0.1,
                spacing_m: 5.0,
                lr_mult: 10.0,
            },
            ..TrainOptions::default()
        };
        let err = check_options(&opts).unwrap_err().to_string();
        assert!(err.contains("multi-staged"), "{err}");
    }
}
