//! `mcl-dlf train` (fine-tune or train MinkUNeXt on mapping drives) and `mcl-dlf recall` (place-recognition recall
//! of any weights or of Scan Context).

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use mcl_dlf::dataset::{self, Session};
use mcl_dlf::net::descriptor::{Orientation, PlaceDescriptor};
use mcl_dlf::net::scancontext::ScanContext;
use mcl_dlf::net::{MinkConfig, MinkUNeXt, MinkUNeXtDescriptor, weights};
use mcl_dlf::train::evaluate::recall_of;
use mcl_dlf::train::sampler::BatchSampler;
use mcl_dlf::train::trainer::{
    EpochRecord, LossKind, RunPaths, ScanSet, TrainOptions, train_sites,
};
use mcl_dlf::train::tuples::TupleRadii;
use std::path::{Path, PathBuf};

/// Loss choice on the command line.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum LossArg {
    /// Truncated Smooth AP (MinkUNeXt's loss).
    SmoothAp,
    /// Batch-hard triplet.
    Triplet,
    /// Proxy-NCA: every scan ranked against a learned embedding of every training place.
    Proxy,
}

/// Batch samplers selectable on the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum SamplerArg {
    /// Anchors at random over the whole training set.
    Random,
    /// Anchors from one neighbourhood per batch.
    Local,
    /// Anchors chained through the current hardest negatives (an index of every training scan's embedding).
    Mined,
}

/// Arguments of `train`.
#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Dataset root (NCLT layout: <root>/<session>/velodyne_sync, <root>/ground_truth).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Training (mapping) sessions, comma-separated.
    #[arg(long, value_delimiter = ',', required = true)]
    pub sessions: Vec<String>,
    /// Drives of another site added to the training data (pretraining data: more places and months), as
    /// `DIR` (every session under DIR) or `DIR:S1,S2`; repeatable. Scans of different sites are never positives.
    /// Validation still uses the --dataset drives only.
    #[arg(long = "extra-site", value_name = "DIR[:SESSIONS]")]
    pub extra_sites: Vec<String>,
    /// Validation session (queries against the training sessions after every epoch).
    #[arg(long)]
    pub val_session: String,
    /// Architecture: tiny, small or paper.
    #[arg(long, default_value = "tiny")]
    pub config: MinkConfig,
    /// Initial weights (fine-tuning); their config must equal --config. Default: Kaiming initialisation.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Output weights (checkpoints, optimiser state and history are written beside it).
    #[arg(long)]
    pub out: PathBuf,
    /// Epochs.
    #[arg(long, default_value_t = 10)]
    pub epochs: usize,
    /// Seed (initialisation, sampling, augmentation).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Scans per batch.
    #[arg(long, default_value_t = 16)]
    pub batch_size: usize,
    /// Base learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Positives lie within this distance, metres.
    #[arg(long, default_value_t = 10.0)]
    pub pos_radius: f64,
    /// Negatives lie beyond this distance, metres.
    #[arg(long, default_value_t = 25.0)]
    pub neg_radius: f64,
    /// Loss.
    #[arg(long, value_enum, default_value = "smooth-ap")]
    pub loss: LossArg,
    /// Training scans at least this far apart along each drive, metres.
    #[arg(long, default_value_t = 2.0)]
    pub scan_spacing: f64,
    /// Validation scans at least this far apart, metres.
    #[arg(long, default_value_t = 2.0)]
    pub val_spacing: f64,
    /// At most this many batches per epoch (0 = all).
    #[arg(long, default_value_t = 0)]
    pub max_batches: usize,
    /// Cross-batch memory: rank each batch also against the embeddings of this many recent training scans
    /// (constants; 0 = off, the reference's in-batch loss). A few thousand stands in for the reference's
    /// 2,048-cloud batches.
    #[arg(long, default_value_t = 0)]
    pub memory: usize,
    /// Smooth AP sigmoid temperature (the reference's 0.01).
    #[arg(long, default_value_t = 0.01)]
    pub tau: f64,
    /// Triplet margin.
    #[arg(long, default_value_t = 0.5)]
    pub margin: f64,
    /// Proxy loss: softmax temperature on squared descriptor distances in units of their batch mean.
    #[arg(long, default_value_t = 0.1)]
    pub proxy_temperature: f64,
    /// Proxy loss: places at least this far apart along the drives, metres (at most --pos-radius).
    #[arg(long, default_value_t = 5.0)]
    pub proxy_spacing: f64,
    /// Proxy loss: the proxies' learning rate as a multiple of --lr.
    #[arg(long, default_value_t = 10.0)]
    pub proxy_lr_mult: f64,
    /// Batch anchors: `random` over the whole training set (the reference), or `local`: the places of a batch
    /// from one neighbourhood of --neighbourhood metres, so that a small batch's negatives are the neighbours
    /// retrieval confuses.
    #[arg(long, value_enum, default_value = "random")]
    pub batch_sampler: SamplerArg,
    /// Radius of a local batch's neighbourhood, metres.
    #[arg(long, default_value_t = 75.0)]
    pub neighbourhood: f64,
    /// Turn off the full-circle yaw augmentation.
    #[arg(long)]
    pub no_yaw_augmentation: bool,
    /// North-up training: every training scan turned by its ground-truth yaw, yaw augmentation only
    /// ±180°/K, and the weights marked so that a query is described turned by K equally spaced yaws and a map
    /// node once, by its known yaw (0 = learned yaw invariance, full-circle augmentation).
    #[arg(long, default_value_t = 0)]
    pub north_up: usize,
    /// Mined sampler: each further anchor is one of this many current hardest negatives of an earlier one.
    #[arg(long, default_value_t = 8)]
    pub mine_top: usize,
    /// Mined sampler: share of a batch's further anchors that are mined (the rest at random).
    #[arg(long, default_value_t = 0.75)]
    pub mine_share: f64,
    /// Mined sampler: refresh the hard-negative index every this many steps (0 = at epoch starts only).
    #[arg(long, default_value_t = 0)]
    pub mine_every: usize,
    /// Validate each epoch on at most this many evenly spaced queries (0 = all of them).
    #[arg(long, default_value_t = 0)]
    pub val_max_queries: usize,
    /// Before training, estimate the BatchNorm statistics with this many forward passes (no weight change), so
    /// that epoch 0 of the history is the honest baseline. `--epochs 0` writes that baseline network.
    #[arg(long, default_value_t = 20)]
    pub estimate_bn: usize,
    /// Multi-staged backpropagation: the loss ranks the whole --batch-size batch exactly, the gradient flowing
    /// through chunks of this many scans (one chunk's graph in memory; BatchNorm statistics per chunk). 0 = one
    /// graph per batch. E.g. `--batch-size 128 --stage-chunk 16`.
    #[arg(long, default_value_t = 0)]
    pub stage_chunk: usize,
    /// Share of the (non-validation) training scans whose hard-negative index rows are recomputed at every
    /// epoch's end, (0, 1]; mined batches overwrite their own rows at every step, and the validation
    /// database is always recomputed.
    #[arg(long, default_value_t = 1.0)]
    pub refresh_share: f64,
    /// Continue from the checkpoint beside --out.
    #[arg(long)]
    pub resume: bool,
    /// Print the final summary as JSON.
    #[arg(long)]
    pub json: bool,
}

fn open_sessions(root: &Path, names: &[String]) -> Result<Vec<Session>> {
    names
        .iter()
        .map(|n| {
            let dir = root.join(n);
            if !dir.is_dir() {
                bail!("session {n}: no folder {}", dir.display());
            }
            dataset::open(&dir)
                .with_context(|| format!("opening session {n} in {}", root.display()))
        })
        .collect()
}

/// The sessions of an `--extra-site` argument: `DIR` (every folder under DIR with a `velodyne_sync` folder,
/// sorted) or `DIR:S1,S2`.
fn extra_site_sessions(arg: &str) -> Result<Vec<Session>> {
    let (dir, names) = match arg.split_once(':') {
        Some((d, list)) => (
            PathBuf::from(d),
            list.split(',')
                .filter(|s| !s.is_empty())
                .map(str::to_owned)
                .collect::<Vec<_>>(),
        ),
        None => {
            let dir = PathBuf::from(arg);
            let mut names = Vec::new();
            for e in std::fs::read_dir(&dir).with_context(|| {
                format!("--extra-site {}: cannot list the folder", dir.display())
            })? {
                let e = e?;
                if e.path().join("velodyne_sync").is_dir() {
                    names.push(e.file_name().to_string_lossy().into_owned());
                }
            }
            names.sort();
            (dir, names)
        }
    };
    if names.is_empty() {
        bail!("--extra-site {arg}: no sessions (folders with velodyne_sync) found");
    }
    open_sessions(&dir, &names).with_context(|| format!("--extra-site {arg}"))
}

fn write_history(paths: &RunPaths, out: &Path, history: &[EpochRecord]) -> Result<()> {
    let csv = PathBuf::from(format!("{}.history.csv", out.display()));
    let mut text = String::from("epoch,loss,recall_at_1,recall_at_1pct,lr,seconds\n");
    for h in history {
        text += &format!(
            "{},{:.6},{:.4},{:.4},{:.3e},{:.1}\n",
            h.epoch, h.loss, h.recall_at_1, h.recall_at_1pct, h.lr, h.seconds
        );
    }
    std::fs::write(&csv, text).with_context(|| format!("writing {}", csv.display()))?;
    let png = PathBuf::from(format!("{}.recall.png", out.display()));
    mcl_dlf::train::plot::recall_curve(history, &png)
        .map_err(|e| anyhow::anyhow!("writing {}: {e}", png.display()))?;
    let _ = paths;
    Ok(())
}

/// Runs `train`.
pub fn run_train(args: TrainArgs) -> Result<()> {
    let mut train_sessions = open_sessions(&args.dataset, &args.sessions)?;
    let mut sites = vec![0usize; train_sessions.len()];
    for (k, extra) in args.extra_sites.iter().enumerate() {
        let more = extra_site_sessions(extra)?;
        sites.extend(std::iter::repeat_n(k + 1, more.len()));
        train_sessions.extend(more);
    }
    let val_sessions = open_sessions(&args.dataset, std::slice::from_ref(&args.val_session))
        .context("the validation session is required")?;
    let model = match &args.init {
        Some(w) => {
            weights::load(w, args.config)
                .with_context(|| format!("--init {} vs --config {}", w.display(), args.config))?
                .0
        }
        None => MinkUNeXt::init(args.config, args.seed)?,
    };
    let mut opts = TrainOptions {
        epochs: args.epochs,
        batch_size: args.batch_size,
        radii: TupleRadii {
            pos_radius: args.pos_radius,
            neg_radius: args.neg_radius,
        },
        loss: match args.loss {
            LossArg::SmoothAp => LossKind::SmoothAp {
                tau: args.tau,
                positives_per_query: 4,
            },
            LossArg::Triplet => LossKind::Triplet {
                margin: args.margin,
            },
            LossArg::Proxy => LossKind::Proxy {
                temperature: args.proxy_temperature,
                spacing_m: args.proxy_spacing,
                lr_mult: args.proxy_lr_mult,
            },
        },
        memory: args.memory,
        scan_spacing_m: args.scan_spacing,
        val_spacing_m: args.val_spacing,
        max_batches_per_epoch: args.max_batches,
        seed: args.seed,
        sampler: match args.batch_sampler {
            SamplerArg::Random => BatchSampler::Random,
            SamplerArg::Local => BatchSampler::Local {
                radius_m: args.neighbourhood,
            },
            SamplerArg::Mined => BatchSampler::Mined {
                top: args.mine_top,
                share: args.mine_share,
            },
        },
        mine_every: args.mine_every,
        val_max_queries: args.val_max_queries,
        estimate_bn_batches: args.estimate_bn,
        stage_chunk: args.stage_chunk,
        refresh_share: args.refresh_share,
        ..TrainOptions::default()
    };
    opts.adam.lr = args.lr;
    opts.augment.random_yaw = !args.no_yaw_augmentation;
    if args.north_up > 0 {
        if args.north_up > 64 {
            bail!("--north-up takes 1..=64 query yaws, got {}", args.north_up);
        }
        opts.orientation = Orientation::NorthUp {
            rotations: args.north_up,
        };
        opts.augment.random_yaw = false;
        // The heading error a query's nearest turned copy leaves, and a little more.
        opts.augment.max_yaw_deg = 180.0 / args.north_up as f64 * 1.1;
    }
    if !(0.0..=1.0).contains(&args.mine_share) || args.mine_top == 0 {
        bail!("--mine-share must lie in [0, 1] and --mine-top be at least 1");
    }
    let positive = |v: f64| v.is_finite() && v > 0.0;
    if !positive(args.neighbourhood) {
        bail!("--neighbourhood must be a positive distance in metres");
    }
    if !(positive(args.tau) && positive(args.margin)) {
        bail!("--tau and --margin must be positive");
    }
    if !(positive(args.proxy_temperature) && positive(args.proxy_lr_mult)) {
        bail!("--proxy-temperature and --proxy-lr-mult must be positive");
    }
    if matches!(args.loss, LossArg::Proxy) && args.memory > 0 {
        bail!(
            "--memory ranks against remembered scans; the proxy loss ranks against places: use one"
        );
    }
    if args.pos_radius <= 0.0 || args.neg_radius < args.pos_radius {
        bail!("need 0 < --pos-radius <= --neg-radius");
    }
    let paths = RunPaths::beside(&args.out);
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("epoch {prefix} [{bar:30}] {pos}/{len} loss {msg} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let name = args
        .out
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "minkunext".into());
    let report = train_sites(
        &model,
        &train_sessions,
        &sites,
        &val_sessions,
        &opts,
        &paths,
        args.resume,
        &name,
        |epoch, b, n, loss| {
            if b == 1 {
                bar.set_length(n as u64);
                bar.set_position(0);
                bar.set_prefix(format!("{epoch}/{}", opts.epochs));
            }
            bar.set_position(b as u64);
            bar.set_message(format!("{loss:.4}"));
        },
    )?;
    bar.finish_and_clear();
    write_history(&paths, &args.out, &report.history)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!("epoch  loss     recall@1  recall@1%  s");
        for h in &report.history {
            println!(
                "{:5}  {:.4}   {:.3}     {:.3}      {:.0}",
                h.epoch, h.loss, h.recall_at_1, h.recall_at_1pct, h.seconds
            );
        }
        println!(
            "{} training scans ({} from extra sites, {} without positives), {} validation queries ({} skipped: no map scan within {} m)",
            report.train_scans,
            report.extra_site_scans,
            report.scans_without_positive,
            report.val_queries,
            report.val_skipped,
            args.pos_radius
        );
        println!("weights: {}", args.out.display());
    }
    Ok(())
}

/// Which descriptor `recall` evaluates.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum DescriptorArg {
    /// MinkUNeXt with --weights.
    Minkunext,
    /// Scan Context (no weights).
    Scancontext,
}

/// Arguments of `recall`.
#[derive(Args, Debug)]
pub struct RecallArgs {
    /// Dataset root.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Map (database) sessions, comma-separated.
    #[arg(long, value_delimiter = ',', required = true)]
    pub map_sessions: Vec<String>,
    /// Query session.
    #[arg(long)]
    pub query_session: String,
    /// Descriptor.
    #[arg(long, value_enum, default_value = "minkunext")]
    pub descriptor: DescriptorArg,
    /// MinkUNeXt weights (safetensors).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// A query is correct when the retrieved scan lies within this distance, metres.
    #[arg(long, default_value_t = 10.0)]
    pub radius: f64,
    /// Database and query scans at least this far apart, metres.
    #[arg(long, default_value_t = 2.0)]
    pub spacing: f64,
    /// Print one JSON object (keys recall_at_1, recall_at_1pct, queries, skipped_no_positive, top_k_1pct,
    /// median_wrong_top1_m).
    #[arg(long)]
    pub json: bool,
}

/// Runs `recall`.
pub fn run_recall(args: RecallArgs) -> Result<()> {
    let db_sessions = open_sessions(&args.dataset, &args.map_sessions)?;
    let q_sessions = open_sessions(&args.dataset, std::slice::from_ref(&args.query_session))?;
    let desc: Box<dyn PlaceDescriptor> = match args.descriptor {
        DescriptorArg::Scancontext => Box::new(ScanContext::new(Default::default())?),
        DescriptorArg::Minkunext => {
            let w = args
                .weights
                .as_ref()
                .context("--descriptor minkunext needs --weights")?;
            let (model, info) = weights::load_any(w)?;
            Box::new(MinkUNeXtDescriptor::new(model).with_orientation(info.orientation()?))
        }
    };
    let db = ScanSet::along(&db_sessions, args.spacing);
    let queries = ScanSet::along(&q_sessions, args.spacing);
    let r = recall_of(
        desc.as_ref(),
        &db_sessions,
        &db,
        &q_sessions,
        &queries,
        args.radius,
    )?;
    if args.json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        println!(
            "recall@1 {:.3}  recall@1% {:.3} (top {})  queries {}  skipped {}  database {}  wrong top-1 median {}",
            r.recall_at_1,
            r.recall_at_1pct,
            r.top_k_1pct,
            r.queries,
            r.skipped_no_positive,
            db.len(),
            r.median_wrong_top1_m
                .map_or_else(|| "-".to_string(), |m| format!("{m:.0} m"))
        );
    }
    Ok(())
}
