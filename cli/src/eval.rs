//! `objloc eval`: registration measured the paper's way on a dataset folder
//! (contract in `docs/design.md`): seeded random yaw per query, optional
//! degradation, RR at three thresholds in 3-D and in the plane, latency on
//! one thread.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::ValueEnum;
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use objloc_core::codec::{decode, encode, Codec, CompactParams};
use objloc_core::degrade::Degrade;
use objloc_core::io::Dataset;
use objloc_core::metrics::{median, percentile, pose_error, recall, PoseError, THRESHOLDS};
use objloc_core::registration::{
    register, Estimator, GeometricMatcher, IcpMode, Matcher, PreparedSet, RegistrationParams,
};
use objloc_core::{ClassFilter, Pose};
use objloc_learned::{LearnedMatcher, LearnedModel, Mode};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;
use std::sync::Arc;

use crate::ClassesArg;

/// The decision rule.
#[derive(Debug, Clone, Copy, ValueEnum, PartialEq, Eq)]
pub enum DecisionArg {
    /// Fixed inlier counts.
    Counts,
    /// Significance test + uncertainty budget.
    Significance,
}

/// Which matcher proposes correspondences.
#[derive(Debug, Clone, Copy, ValueEnum, PartialEq, Eq)]
pub enum MatcherArg {
    /// Learning-free: signatures + consistency graph + maximum clique.
    Geometric,
    /// The paper's learned matcher (ONNX).
    Learned,
    /// Learned correspondences checked by the geometric consistency graph.
    Hybrid,
}

/// Initial-pose estimator.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum EstimatorArg {
    /// Weighted SVD.
    Svd,
    /// RANSAC then SVD on the inliers.
    Ransac,
}

/// ICP degrees of freedom.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum IcpArg {
    /// Six at every stage.
    Full,
    /// Yaw and x, y, z.
    Planar,
    /// Planar stages, then 6 DoF when ≥ 16 correspondences.
    Auto,
}

/// Arguments of `objloc eval`.
#[derive(clap::Args)]
pub struct Args {
    /// Dataset folder: frames/NNNNNN.csv and pair files.
    #[arg(long)]
    dataset: PathBuf,
    /// Pair file, relative to the dataset folder.
    #[arg(long, default_value = "pairs.csv")]
    pairs: PathBuf,
    /// Matcher.
    #[arg(long, value_enum, default_value = "geometric")]
    matcher: MatcherArg,
    /// Initial-pose estimator.
    #[arg(long, value_enum, default_value = "svd")]
    estimator: EstimatorArg,
    /// Classes kept in both sets.
    #[arg(long, value_enum, default_value = "all")]
    classes: ClassesArg,
    /// Seed of all randomness (each pair derives its own from seed and index).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Evaluate only the first N pairs.
    #[arg(long)]
    limit: Option<usize>,
    /// Corrupt each query: dropout=…,jitter_m=…,spurious=…,class_flip=… (any subset).
    #[arg(long)]
    degrade: Option<String>,
    /// Keep queries in their own frame (no random yaw).
    #[arg(long)]
    no_perturb: bool,
    /// Each query carries its roll and pitch relative to the map frame's
    /// vertical, from the ground truth + N(0, S) degrees each (an IMU's), and
    /// is levelled with them: registration solves x, y, z and yaw only.
    #[arg(long)]
    attitude_sigma_deg: Option<f64>,
    /// Worker threads across pairs (timings are per registration either way).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// ICP degrees of freedom: full (6), planar (yaw, x, y, z), auto (planar, 6-DoF polish with enough objects).
    #[arg(long, value_enum, default_value = "auto")]
    icp: IcpArg,
    /// Draw the error CDFs to this PNG.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Write the results as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Geometric matcher parameters as JSON (GeometricParams; absent keys keep defaults).
    #[arg(long)]
    matcher_params: Option<PathBuf>,
    /// Registration parameters as JSON (RegistrationParams; absent keys keep defaults).
    #[arg(long)]
    registration_params: Option<PathBuf>,
    /// Fewest inliers of a localised answer (default: the library's).
    #[arg(long)]
    min_inliers: Option<usize>,
    /// Send each query through the compact codec at this step first
    /// (millimetres, 1–1000), as a vehicle would: what the step costs in recall.
    #[arg(long)]
    quantize_mm: Option<u16>,
    /// The vertical step of `--quantize-mm` [default: the same].
    #[arg(long, requires = "quantize_mm")]
    quantize_z_mm: Option<u16>,
    /// How an answer's support is judged: `significance` (the a-contrario test
    /// and the uncertainty budget, the default) or `counts` (fixed inlier counts,
    /// the rule before issue 12) [default: the library's].
    #[arg(long, value_enum)]
    decision: Option<DecisionArg>,
    /// Rival support ratio that makes an answer ambiguous (default: the library's).
    #[arg(long)]
    ambiguity_ratio: Option<f64>,
    /// ONNX model of the learned/hybrid matchers (default: the one built in).
    #[arg(long)]
    model: Option<PathBuf>,
    /// The ONNX Runtime library (libonnxruntime.so) for the learned/hybrid
    /// matchers [default: ORT_DYLIB_PATH, else .ort/ of scripts/setup-ort.sh,
    /// else the python3 onnxruntime wheel].
    #[arg(long, env = "OBJLOC_ORT_LIBRARY")]
    ort_library: Option<PathBuf>,
    /// Learned-matcher parameters as JSON (LearnedParams: top_k_svd, top_k_ransac, hybrid_candidates).
    #[arg(long)]
    learned_params: Option<PathBuf>,
    /// Write one CSV line per pair (outcome, errors, inliers, inliers under ground truth).
    #[arg(long)]
    pairs_out: Option<PathBuf>,
}

/// One evaluated pair.
pub struct PairResult {
    /// Localised or not.
    pub localised: bool,
    /// Reason kind when not localised.
    pub reason: Option<String>,
    /// Error of the reported (or best, when not localised) pose.
    pub error: Option<PoseError>,
    /// Query prepare + register, ms.
    pub ms: f64,
    /// Inliers of the reported pose.
    pub inliers: usize,
    /// Inliers of the best rival pose.
    pub rival_inliers: usize,
    /// Size of the chosen hypothesis' core.
    pub hypothesis_size: usize,
    /// Inliers the ground-truth pose would have (what the pair allows).
    pub gt_inliers: usize,
    /// Objects in the query and map sets.
    pub sizes: (usize, usize),
    /// Stage times of the registration.
    pub times: objloc_core::registration::StageTimes,
    /// Significance of the best pose and of its rival (log₁₀ NFA).
    pub log10_nfa: (f64, f64),
    /// The units of evidence and the radius scale that decided the NFA.
    pub nfa_at: (usize, f64),
    /// 1σ of the position (largest axis, m) and of the heading (°).
    pub sigma: (f64, f64),
    /// Whether the planar and yaw errors lie within 2σ (localised pairs with a covariance).
    pub within_2sigma: Option<(bool, bool)>,
}

fn yaw_pose(yaw: f64) -> Pose {
    Pose::from_parts(Translation3::identity(), UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw))
}

/// Runs `objloc eval`.
pub fn run(args: Args) -> Result<()> {
    let geometric = GeometricMatcher::new(read_json_or_default(args.matcher_params.as_ref())?);
    if let Some(lib) = &args.ort_library {
        objloc_learned::runtime::use_library(lib);
    }
    let learned = |mode| -> Result<Arc<LearnedMatcher>> {
        let model = match &args.model {
            Some(p) => LearnedModel::from_file(p),
            None => LearnedModel::bundled(),
        }
        .context("the learned matcher")?;
        let params = read_json_or_default(args.learned_params.as_ref())?;
        Ok(Arc::new(LearnedMatcher::new(Arc::new(model), mode, params, geometric.clone())))
    };
    let learned_matcher = match args.matcher {
        MatcherArg::Geometric => None,
        MatcherArg::Learned => Some(learned(Mode::Learned)?),
        MatcherArg::Hybrid => Some(learned(Mode::Hybrid)?),
    };
    let matcher: Arc<dyn Matcher> = match &learned_matcher {
        Some(m) => m.clone(),
        None => Arc::new(geometric.clone()),
    };
    let degrade = args.degrade.as_deref().map(Degrade::parse).transpose().map_err(anyhow::Error::msg)?;
    let dataset = Dataset::open(&args.dataset, &args.pairs)?;
    let filter: ClassFilter = args.classes.into();
    let mut params: RegistrationParams = read_json_or_default(args.registration_params.as_ref())?;
    params.estimator = match args.estimator {
        EstimatorArg::Svd => Estimator::Svd,
        EstimatorArg::Ransac => Estimator::Ransac,
    };
    params.icp.mode = match args.icp {
        IcpArg::Full => IcpMode::Full,
        IcpArg::Planar => IcpMode::Planar,
        IcpArg::Auto => IcpMode::Auto,
    };
    if let Some(m) = args.min_inliers {
        params.min_inliers = m;
    }
    if let Some(d) = args.decision {
        params.decision = match d {
            DecisionArg::Counts => objloc_core::registration::DecisionRule::Counts,
            DecisionArg::Significance => objloc_core::registration::DecisionRule::Significance,
        };
    }
    if let Some(r) = args.ambiguity_ratio {
        params.ambiguity_ratio = r;
    }
    let quantize = args.quantize_mm.map(|mm| {
        Codec::Compact(CompactParams { resolution_mm: mm, z_resolution_mm: args.quantize_z_mm.unwrap_or(mm) })
    });
    if let Some(Codec::Compact(p)) = quantize {
        p.validate()?;
    }
    let pairs: Vec<_> = dataset.pairs.iter().enumerate().take(args.limit.unwrap_or(usize::MAX)).collect();
    if pairs.is_empty() {
        bail!("{}: no pairs", args.pairs.display());
    }
    params.validate().map_err(anyhow::Error::msg)?;
    let noise = params.centroid_noise.clone();
    let maps: BTreeMap<u32, PreparedSet> =
        dataset.frames.iter().map(|(f, s)| (*f, PreparedSet::with_noise(&s.filtered(filter), &noise))).collect();

    let bar = ProgressBar::new(pairs.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} pairs, {eta} left").expect("static template"),
    );
    bar.set_message(format!("eval {}", dataset.pairs_file));
    let pool = rayon::ThreadPoolBuilder::new().num_threads(args.threads.max(1)).build().context("thread pool")?;
    let started = Instant::now();
    let results: Result<Vec<PairResult>> = pool.install(|| {
        pairs
            .par_iter()
            .map(|(index, pair)| {
                let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
                rng.set_stream(*index as u64);
                let yaw =
                    if args.no_perturb { 0.0 } else { rng.random_range(-std::f64::consts::PI..std::f64::consts::PI) };
                let t_perturbed_from_que = yaw_pose(yaw);
                let mut query = dataset.frames[&pair.que_frame].filtered(filter).transformed(&t_perturbed_from_que);
                if let Some(d) = &degrade {
                    query = d.apply(&query, &mut rng);
                }
                if let Some(codec) = quantize {
                    query = decode(&encode(&query, codec)?)?;
                }
                let mut truth = pair.t_src_from_que * t_perturbed_from_que.inverse();
                let mut p = params.clone();
                p.seed = rng.random();
                // The vehicle's IMU: the truth's roll and pitch, noisy; the
                // query is levelled with them and scored as levelled.
                let levelled = args.attitude_sigma_deg.map(|s| {
                    let (roll, pitch, _) = truth.rotation.euler_angles();
                    let mut noisy = |a: f64| a + s.to_radians() * objloc_core::degrade::gaussian(&mut rng);
                    objloc_core::registration::t_level_from_tilted(noisy(roll), noisy(pitch))
                });
                if let Some(t_level_from_query) = &levelled {
                    query = query.transformed(t_level_from_query);
                    truth *= t_level_from_query.inverse();
                    p.levelled_query = true;
                }
                let t = Instant::now();
                let q = PreparedSet::with_noise(&query, &noise);
                let reg = register(&q, &maps[&pair.src_frame], matcher.as_ref(), &p)?;
                let ms = t.elapsed().as_secs_f64() * 1e3;
                let times = reg.times;
                bar.inc(1);
                let map = &maps[&pair.src_frame];
                let error = reg.t_map_from_query.map(|e| pose_error(&e, &truth));
                Ok(PairResult {
                    inliers: reg.inliers,
                    rival_inliers: reg.rival_inliers,
                    hypothesis_size: reg.hypothesis_size,
                    gt_inliers: objloc_core::registration::count_inliers(&q, map, &truth, p.inlier_base_m),
                    sizes: (q.len(), map.len()),
                    times,
                    localised: reg.is_localised(),
                    reason: reg.not_localised.as_ref().map(reason_kind),
                    error,
                    ms,
                    log10_nfa: (reg.log10_nfa, reg.rival_log10_nfa),
                    nfa_at: (reg.nfa_units, reg.nfa_radius_scale),
                    sigma: (reg.sigma_position_m, reg.sigma_yaw_deg),
                    within_2sigma: error.filter(|_| reg.covariance.is_some()).map(|e| {
                        (e.rte_planar_m <= 2.0 * reg.sigma_position_m, e.rre_yaw_deg <= 2.0 * reg.sigma_yaw_deg)
                    }),
                })
            })
            .collect()
    });
    bar.finish_and_clear();
    let results = results.context("a pair failed (no result is reported for a run with failures)")?;
    let wall_s = started.elapsed().as_secs_f64();
    let summary = summarise(&args, matcher.name(), &dataset, filter, &results, degrade, wall_s);
    print_table(&summary);
    if let Some(path) = &args.plot {
        let localised: Vec<PoseError> = results.iter().filter(|r| r.localised).filter_map(|r| r.error).collect();
        crate::plot::error_cdfs(
            path,
            &localised,
            results.len(),
            &format!("{} · {}", summary.dataset, dataset.pairs_file),
        )?;
        println!("plot: {}", path.display());
    }
    if let Some(path) = &args.json {
        crate::write_json(path, &serde_json::to_value(&summary)?)?;
    }
    if let Some(path) = &args.pairs_out {
        write_pairs_out(path, &pairs, &results)?;
    }
    Ok(())
}

fn write_pairs_out(path: &PathBuf, pairs: &[(usize, &objloc_core::io::Pair)], results: &[PairResult]) -> Result<()> {
    use std::fmt::Write as _;
    let mut s = String::from("index,src_frame,que_frame,localised,reason,rte_m,rre_deg,rte_planar_m,rre_yaw_deg,inliers,rival_inliers,hypothesis_size,gt_inliers,query_objects,map_objects,log10_nfa,rival_log10_nfa,nfa_units,nfa_radius_scale,sigma_position_m,sigma_yaw_deg,ms\n");
    for ((index, pair), r) in pairs.iter().zip(results) {
        let e = r.error.map_or(",,,".to_string(), |e| {
            format!("{:.4},{:.4},{:.4},{:.4}", e.rte_3d_m, e.rre_3d_deg, e.rte_planar_m, e.rre_yaw_deg)
        });
        let _ = writeln!(
            s,
            "{index},{},{},{},{},{e},{},{},{},{},{},{},{:.3},{:.3},{},{:.3},{:.4},{:.4},{:.3}",
            pair.src_frame,
            pair.que_frame,
            r.localised,
            r.reason.as_deref().unwrap_or(""),
            r.inliers,
            r.rival_inliers,
            r.hypothesis_size,
            r.gt_inliers,
            r.sizes.0,
            r.sizes.1,
            r.log10_nfa.0,
            r.log10_nfa.1,
            r.nfa_at.0,
            r.nfa_at.1,
            r.sigma.0,
            r.sigma.1,
            r.ms
        );
    }
    std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
}

/// Parameters from a JSON file (absent keys keep their defaults), or the defaults.
pub fn read_json_or_default<T: serde::de::DeserializeOwned + Default>(path: Option<&PathBuf>) -> Result<T> {
    match path {
        None => Ok(T::default()),
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
        }
    }
}

fn reason_kind(r: &objloc_core::registration::NotLocalised) -> String {
    serde_json::to_value(r).ok().and_then(|v| v["kind"].as_str().map(String::from)).unwrap_or_default()
}

/// Recall in percent at the paper's three thresholds (JSON keys fixed).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Recall {
    /// At 0.3 m / 1°.
    #[serde(rename = "0.3m_1deg")]
    pub at_0_3m_1deg: f64,
    /// At 0.5 m / 5°.
    #[serde(rename = "0.5m_5deg")]
    pub at_0_5m_5deg: f64,
    /// At 2 m / 5°.
    #[serde(rename = "2m_5deg")]
    pub at_2m_5deg: f64,
}

impl Recall {
    /// Percentages of `total` pairs (rounded to 0.01), `errors` of the localised ones.
    pub fn of(errors: &[PoseError], total: usize, planar: bool) -> Recall {
        let r = recall(errors, total, planar).map(|v| (v * 100.0).round() / 100.0);
        debug_assert_eq!(THRESHOLDS.map(|t| t.2), ["0.3m_1deg", "0.5m_5deg", "2m_5deg"]);
        Recall { at_0_3m_1deg: r[0], at_0_5m_5deg: r[1], at_2m_5deg: r[2] }
    }
}

/// Recall in 3-D and in the ground plane.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct RecallTable {
    /// RTE ‖t̂ − t‖, RRE geodesic.
    #[serde(rename = "3d")]
    pub three_d: Recall,
    /// RTE on x, y; RRE on yaw.
    pub planar: Recall,
}

/// How often the reported uncertainty covers the real error.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Calibration {
    /// Localised pairs whose planar error ≤ 2·√λmax of the x, y covariance, %.
    pub xy_within_2sigma_pct: f64,
    /// Localised pairs whose |yaw error| ≤ 2σ_yaw, %.
    pub yaw_within_2sigma_pct: f64,
    /// Localised pairs with a covariance (the denominator).
    pub pairs: usize,
}

/// Stage medians, ms.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct StageMedians {
    /// Preparing the query set.
    pub prepare_query: f64,
    /// Matching.
    #[serde(rename = "match")]
    pub matching: f64,
    /// Initial estimates and ICP.
    pub estimate_and_icp: f64,
}

/// The `objloc eval` summary: the JSON keys of the design notes, and more.
#[derive(Debug, Clone, Serialize)]
pub struct EvalSummary {
    /// The dataset folder's name.
    pub dataset: String,
    /// The pair file.
    pub pairs_file: String,
    /// `geometric`, `learned` or `hybrid`.
    pub matcher: String,
    /// `svd` or `ransac`.
    pub estimator: String,
    /// `static` or `all`.
    pub classes: String,
    /// The query corruption, if any.
    pub degrade: Option<Degrade>,
    /// Whether each query got a random yaw.
    pub perturb_yaw: bool,
    /// The compact-codec step queries went through, millimetres (none: exact).
    pub quantize_mm: Option<u16>,
    /// ICP mode.
    pub icp: String,
    /// The run's seed.
    pub seed: u64,
    /// Pairs evaluated.
    pub pairs: usize,
    /// Pairs answered with a pose.
    pub localised: usize,
    /// Pairs refused.
    pub not_localised: usize,
    /// Refusals by reason.
    pub not_localised_by_reason: BTreeMap<String, usize>,
    /// Localised but wrong (the wrong-answer rule of `objloc_core::metrics`).
    pub wrong_confident: usize,
    /// Registration recall.
    pub rr: RecallTable,
    /// Medians over the localised pairs.
    pub rte_m_median: f64,
    /// …
    pub rre_deg_median: f64,
    /// …
    pub rte_planar_m_median: f64,
    /// …
    pub rre_yaw_deg_median: f64,
    /// One registration on one thread, ms.
    pub ms_per_pair_median: f64,
    /// …
    pub ms_per_pair_p99: f64,
    /// …
    pub ms_per_pair_max: f64,
    /// Stage medians.
    pub stage_ms_median: StageMedians,
    /// Calibration of the reported covariance over the localised pairs.
    pub calibration: Calibration,
    /// Threads used.
    pub threads: usize,
    /// Wall time of the run, s.
    pub wall_s: f64,
    /// `--attitude-sigma-deg`: queries levelled with a noisy IMU attitude.
    pub attitude_sigma_deg: Option<f64>,
    /// The pairs a registration can verify: the ground truth aligns at least
    /// `min_inliers` (4) objects.
    pub verifiable: Verifiable,
}

/// Recall among the verifiable pairs, percent.
#[derive(Debug, Clone, Serialize)]
pub struct Verifiable {
    /// Pairs whose ground truth aligns ≥ 4 objects.
    pub pairs: usize,
    /// Localised within 2 m / 5° (3-D).
    #[serde(rename = "rr_3d_2m_5deg")]
    pub rr_3d_2m_5deg: f64,
    /// Localised within 2 m / 5° (planar).
    pub rr_planar_2m_5deg: f64,
    /// Localised within 0.5 m / 5° (planar).
    #[serde(rename = "rr_planar_0.5m_5deg")]
    pub rr_planar_0_5m_5deg: f64,
}

fn summarise(
    args: &Args,
    matcher: &str,
    dataset: &Dataset,
    filter: ClassFilter,
    results: &[PairResult],
    degrade: Option<Degrade>,
    wall_s: f64,
) -> EvalSummary {
    let localised: Vec<PoseError> = results.iter().filter(|r| r.localised).filter_map(|r| r.error).collect();
    let total = results.len();
    let mut reasons: BTreeMap<String, usize> = BTreeMap::new();
    for r in results.iter().filter_map(|r| r.reason.clone()) {
        *reasons.entry(r).or_default() += 1;
    }
    let ms: Vec<f64> = results.iter().map(|r| r.ms).collect();
    let stage = |f: fn(&PairResult) -> f64| median(&results.iter().map(f).collect::<Vec<_>>());
    let over = |f: fn(&PoseError) -> f64| median(&localised.iter().map(f).collect::<Vec<_>>());
    let dataset_name = args
        .dataset
        .canonicalize()
        .ok()
        .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .unwrap_or_else(|| args.dataset.display().to_string());
    EvalSummary {
        dataset: dataset_name,
        pairs_file: dataset.pairs_file.clone(),
        matcher: matcher.to_string(),
        estimator: format!("{:?}", args.estimator).to_lowercase(),
        classes: filter.as_str().to_string(),
        degrade,
        perturb_yaw: !args.no_perturb,
        quantize_mm: args.quantize_mm,
        icp: format!("{:?}", args.icp).to_lowercase(),
        seed: args.seed,
        pairs: total,
        localised: localised.len(),
        not_localised: total - localised.len(),
        not_localised_by_reason: reasons,
        wrong_confident: localised.iter().filter(|e| e.is_wrong_3d()).count(),
        rr: RecallTable { three_d: Recall::of(&localised, total, false), planar: Recall::of(&localised, total, true) },
        rte_m_median: over(|e| e.rte_3d_m),
        rre_deg_median: over(|e| e.rre_3d_deg),
        rte_planar_m_median: over(|e| e.rte_planar_m),
        rre_yaw_deg_median: over(|e| e.rre_yaw_deg),
        ms_per_pair_median: median(&ms),
        ms_per_pair_p99: percentile(&ms, 99.0),
        ms_per_pair_max: ms.iter().copied().fold(0.0, f64::max),
        calibration: {
            let covered: Vec<(bool, bool)> =
                results.iter().filter(|r| r.localised).filter_map(|r| r.within_2sigma).collect();
            let pct = |f: fn(&(bool, bool)) -> bool| {
                (1000.0 * covered.iter().filter(|c| f(c)).count() as f64 / covered.len().max(1) as f64).round() / 10.0
            };
            Calibration {
                xy_within_2sigma_pct: pct(|c| c.0),
                yaw_within_2sigma_pct: pct(|c| c.1),
                pairs: covered.len(),
            }
        },
        stage_ms_median: StageMedians {
            prepare_query: stage(|r| r.times.prepare_ms),
            matching: stage(|r| r.times.match_ms),
            estimate_and_icp: stage(|r| r.times.estimate_ms),
        },
        threads: args.threads,
        wall_s,
        attitude_sigma_deg: args.attitude_sigma_deg,
        verifiable: {
            let need = objloc_core::registration::SignificanceParams::default().min_inliers;
            let v: Vec<&PairResult> = results.iter().filter(|r| r.gt_inliers >= need).collect();
            let within = |planar: bool, m: f64| {
                let ok = v
                    .iter()
                    .filter(|r| r.localised)
                    .filter_map(|r| r.error)
                    .filter(|e| if planar { e.within_planar(m, 5.0) } else { e.rte_3d_m <= m && e.rre_3d_deg <= 5.0 })
                    .count();
                100.0 * ok as f64 / v.len().max(1) as f64
            };
            Verifiable {
                pairs: v.len(),
                rr_3d_2m_5deg: within(false, 2.0),
                rr_planar_2m_5deg: within(true, 2.0),
                rr_planar_0_5m_5deg: within(true, 0.5),
            }
        },
    }
}

fn print_table(s: &EvalSummary) {
    println!(
        "{} / {}: {} pairs, matcher {}, estimator {}, classes {}{}",
        s.dataset,
        s.pairs_file,
        s.pairs,
        s.matcher,
        s.estimator,
        s.classes,
        s.degrade
            .as_ref()
            .map_or(String::new(), |d| format!(", degraded {}", serde_json::to_string(d).unwrap_or_default())),
    );
    println!("{:<28} {:>10} {:>10} {:>10}", "registration recall (%)", "0.3m/1°", "0.5m/5°", "2m/5°");
    for (label, r) in [("objloc 3-D", s.rr.three_d), ("objloc planar (x,y; yaw)", s.rr.planar)] {
        println!("{label:<28} {:>10} {:>10} {:>10}", r.at_0_3m_1deg, r.at_0_5m_5deg, r.at_2m_5deg);
    }
    println!("{:<28} {:>10} {:>10} {:>10}", "paper (KITTI 08 revisits)", 87.5, 99.8, "—");
    println!(
        "localised {} · not localised {} {} · wrong-confident {}",
        s.localised,
        s.not_localised,
        serde_json::to_string(&s.not_localised_by_reason).unwrap_or_default(),
        s.wrong_confident
    );
    println!(
        "verifiable pairs (ground truth aligns ≥ 4 objects): {} · RR 3-D 2 m/5° {:.1} % · planar 0.5 m/5° {:.1} %{}",
        s.verifiable.pairs,
        s.verifiable.rr_3d_2m_5deg,
        s.verifiable.rr_planar_0_5m_5deg,
        s.attitude_sigma_deg.map_or(String::new(), |a| format!(" · levelled by an attitude of σ {a}°"))
    );
    println!(
        "median RTE {:.3} m (planar {:.3}) · RRE {:.3}° (yaw {:.3}°)",
        s.rte_m_median, s.rte_planar_m_median, s.rre_deg_median, s.rre_yaw_deg_median
    );
    println!(
        "ms/pair (one registration, one thread): median {:.3} · p99 {:.3} · max {:.3}   (paper: 20 ms)",
        s.ms_per_pair_median, s.ms_per_pair_p99, s.ms_per_pair_max
    );
    println!(
        "calibration: planar error within 2σ {:.1} % · yaw within 2σ {:.1} % (of {} localised)",
        s.calibration.xy_within_2sigma_pct, s.calibration.yaw_within_2sigma_pct, s.calibration.pairs
    );
    let st = &s.stage_ms_median;
    println!(
        "stage medians: prepare query {:.3} · match {:.3} · estimate+ICP {:.3} ms",
        st.prepare_query, st.matching, st.estimate_and_icp
    );
}
