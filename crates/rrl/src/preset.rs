//! Built-in experiments: the paper's Appendix-A preset (SPEC §7).

use std::sync::Arc;

use crate::ambiguity::{AmbiguitySet, L2Ball, Radius, Support};
use crate::eval::{EvalSettings, Problem};
use crate::kernel::DirectKernel;
use crate::model::{generators, Mdp};
use crate::policy::{Direct, PolicyParameterization};
use crate::solve::algorithm1::{Algorithm1Settings, Estimator, GradientMode, Group};
use crate::solve::IterRecord;
use crate::utility::{Shape, StateEntropy};

/// The paper's experiment: 10 states, 5 actions, γ = 0.95, uniform ρ, direct policy and kernel,
/// `s-rect-l2` radius 0.01 around the shipped nominal kernel, state-entropy utility,
/// `θ_0` uniform, `ξ_0 = ξ⁰`, and the paper's Algorithm-1 settings.
pub struct PaperAppendixA {
    /// The model.
    pub mdp: Mdp,
    /// The `s-rect-l2` set.
    pub set: L2Ball,
    /// The problem Algorithm 1 runs on (utility, policy and kernel parameterizations).
    pub problem: Problem,
    /// Algorithm 1's settings (the paper's).
    pub settings: Algorithm1Settings,
    /// The start `θ_0` (uniform).
    pub theta0: Vec<f64>,
    /// The start `ξ_0` (the nominal kernel).
    pub xi0: Vec<f64>,
}

/// Radius of the preset's `s-rect-l2` set.
pub const PAPER_RADIUS: f64 = 0.01;

impl PaperAppendixA {
    /// The preset with the shipped nominal kernel.
    pub fn new() -> Self {
        Self::from_mdp(generators::paper_appendix_a())
    }

    /// The preset on another model (e.g. [`generators::paper_like`] with another seed).
    pub fn from_mdp(mdp: Mdp) -> Self {
        let shape = Shape::new(mdp.n_states(), mdp.n_actions());
        let set = L2Ball::s_rect(
            mdp.kernel(),
            &Radius::Scalar(PAPER_RADIUS),
            Support::Full,
            0.0,
        )
        .expect("the preset's set is valid");
        let policy = Arc::new(Direct::new(shape, 0.0));
        let kernel = Arc::new(DirectKernel::new(set.pattern().clone()));
        let theta0 = policy.uniform();
        let xi0 = set.nominal().values().to_vec();
        let problem = Problem::new(
            &mdp,
            Arc::new(StateEntropy),
            policy,
            kernel,
            EvalSettings::default(),
        );
        PaperAppendixA {
            mdp,
            set,
            problem,
            settings: Algorithm1Settings::default(),
            theta0,
            xi0,
        }
    }

    /// Scaled down for CI: a tenth of the outer iterations, same everything else.
    pub fn quick(mut self) -> Self {
        self.settings.k = 20;
        self.settings.k2 = 30;
        self
    }

    /// Exact gradients in the same loop.
    pub fn exact(mut self) -> Self {
        self.settings.mode = GradientMode::Exact;
        self
    }

    /// Every group with `m` trajectories.
    pub fn with_batch(mut self, m: usize) -> Self {
        for g in &mut self.settings.groups {
            *g = Group {
                m_lambda: m,
                m_grad: m,
                ..*g
            };
        }
        self
    }
}

fn mode_name(settings: &Algorithm1Settings) -> &'static str {
    if settings.mode == GradientMode::Exact {
        "exact"
    } else {
        "sampled"
    }
}

/// The moving-average weight `rrl reproduce --compare` gives the `model-based` estimator.
pub const COMPARE_EMA: f64 = 0.2;

/// Records at the end of a run that the comparison table averages.
pub const COMPARE_TAIL: usize = 50;

impl PaperAppendixA {
    /// Every batch size (`m_λ`, `m_θ`, `m_ξ` of every group) times `x`, rounded, at least 1
    /// (`rrl reproduce --budget X`). `x` must be positive and finite.
    pub fn with_budget(mut self, x: f64) -> Self {
        let scaled = |m: usize| ((m as f64 * x).round() as usize).max(1);
        for g in &mut self.settings.groups {
            g.m_lambda = scaled(g.m_lambda);
            g.m_grad = scaled(g.m_grad);
        }
        self
    }

    /// The runs of `rrl reproduce --compare`, each with a name: exact gradients, then the
    /// `score`, `baseline` and `model-based` estimators (the last with the moving average
    /// [`COMPARE_EMA`] and the jackknife), all on this preset's settings (seed, batch sizes).
    pub fn compare_variants(&self) -> Vec<(&'static str, Algorithm1Settings)> {
        let with = |mode, estimator, ema| Algorithm1Settings {
            mode,
            estimator,
            ema,
            ..self.settings.clone()
        };
        vec![
            ("exact", with(GradientMode::Exact, Estimator::Score, 0.0)),
            ("score", with(GradientMode::Sampled, Estimator::Score, 0.0)),
            (
                "baseline",
                with(GradientMode::Sampled, Estimator::Baseline, 0.0),
            ),
            (
                "model-based",
                with(GradientMode::Sampled, Estimator::ModelBased, COMPARE_EMA),
            ),
        ]
    }
}

/// One row of the comparison table of `rrl reproduce --compare`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct CompareRow {
    /// The run's name (`exact`, `score`, `baseline`, `model-based`).
    pub name: String,
    /// `‖(G_θ, G_ξ)‖` at the returned iterate.
    pub final_norm: f64,
    /// Its mean over the last [`COMPARE_TAIL`] records.
    pub mean_last_50: f64,
    /// `final_norm` over the exact run's.
    pub ratio_to_exact: f64,
    /// Transitions sampled.
    pub samples: u64,
    /// Seconds the solver ran.
    pub seconds: f64,
}

impl CompareRow {
    /// The row of a run from its records and result; `exact_final` is the exact run's final
    /// norm.
    pub fn new(
        name: &str,
        records: &[IterRecord],
        result: &crate::solve::algorithm1::Algorithm1Result,
        exact_final: f64,
    ) -> Self {
        let tail = &records[records.len().saturating_sub(COMPARE_TAIL)..];
        let mean =
            tail.iter().map(IterRecord::grad_map_total).sum::<f64>() / tail.len().max(1) as f64;
        CompareRow {
            name: name.to_string(),
            final_norm: result.grad_map_total(),
            mean_last_50: mean,
            ratio_to_exact: result.grad_map_total() / exact_final,
            samples: result.samples,
            seconds: result.seconds,
        }
    }
}

impl Default for PaperAppendixA {
    fn default() -> Self {
        Self::new()
    }
}

/// What a run of the preset reports (`summary.json` of `rrl reproduce`).
#[derive(Clone, Debug, serde::Serialize)]
pub struct Summary {
    /// `"paper-appendix-a"`.
    pub experiment: &'static str,
    /// `"sampled"` or `"exact"` gradients.
    pub mode: &'static str,
    /// The scaled-down CI run.
    pub quick: bool,
    /// The rrl version.
    pub version: &'static str,
    /// Master seed of the trajectory streams.
    pub seed: u64,
    /// How the run ended.
    pub status: crate::solve::Status,
    /// Algorithm 1's settings.
    pub settings: Algorithm1Settings,
    /// The model, the set and the utility.
    pub model: SummaryModel,
    /// The returned iterate.
    #[serde(rename = "final")]
    pub last: SummaryEnd,
    /// The starting point.
    pub initial: SummaryStart,
    /// Transitions sampled.
    pub samples: u64,
    /// Seconds the solver ran.
    pub seconds: f64,
    /// `π[s][a]` of the returned iterate.
    pub policy: Vec<Vec<f64>>,
}

/// The preset's model in a summary.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SummaryModel {
    /// States.
    pub states: usize,
    /// Actions.
    pub actions: usize,
    /// Discount factor.
    pub gamma: f64,
    /// The ambiguity set.
    pub ambiguity: &'static str,
    /// Its radius.
    pub radius: f64,
    /// The utility.
    pub utility: &'static str,
}

/// The returned iterate in a summary: exact objective and gradient mappings.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SummaryEnd {
    /// `F(θ, ξ)`.
    pub objective: f64,
    /// `‖G_θ‖`.
    pub grad_map_theta: f64,
    /// `‖G_ξ‖`.
    pub grad_map_xi: f64,
    /// `‖(G_θ, G_ξ)‖`, the paper's stationarity measure.
    pub grad_map_total: f64,
    /// Which Phase-II iteration was returned.
    pub returned_iteration: usize,
}

/// The starting point in a summary.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SummaryStart {
    /// `F(θ_0, ξ_0)`.
    pub objective: f64,
    /// `‖(G_θ, G_ξ)‖` at the start.
    pub grad_map_total: f64,
}

impl PaperAppendixA {
    /// `"sampled"` or `"exact"`.
    pub fn mode(&self) -> &'static str {
        mode_name(&self.settings)
    }

    /// The summary of a run of this preset: its result and its first record (the start).
    pub fn summary(
        &self,
        result: &crate::solve::algorithm1::Algorithm1Result,
        first: &crate::solve::IterRecord,
        quick: bool,
    ) -> Summary {
        self.summary_with(&self.settings, result, first, quick)
    }

    /// [`Self::summary`] of a run with other settings than the preset's own (`--compare`).
    pub fn summary_with(
        &self,
        settings: &Algorithm1Settings,
        result: &crate::solve::algorithm1::Algorithm1Result,
        first: &crate::solve::IterRecord,
        quick: bool,
    ) -> Summary {
        Summary {
            experiment: "paper-appendix-a",
            mode: mode_name(settings),
            quick,
            version: crate::VERSION,
            seed: settings.seed,
            status: result.status,
            settings: settings.clone(),
            model: SummaryModel {
                states: self.mdp.n_states(),
                actions: self.mdp.n_actions(),
                gamma: self.mdp.gamma(),
                ambiguity: "s-rect-l2",
                radius: PAPER_RADIUS,
                utility: "state-entropy",
            },
            last: SummaryEnd {
                objective: result.objective,
                grad_map_theta: result.grad_map_theta,
                grad_map_xi: result.grad_map_xi,
                grad_map_total: result.grad_map_total(),
                returned_iteration: result.returned_iteration,
            },
            initial: SummaryStart {
                objective: first.objective,
                grad_map_total: first.grad_map_total(),
            },
            samples: result.samples,
            seconds: result.seconds,
            policy: result
                .policy
                .chunks(self.mdp.n_actions())
                .map(<[f64]>::to_vec)
                .collect(),
        }
    }

    /// The figure's title for a run.
    pub fn title(&self, quick: bool) -> String {
        format!(
            "Algorithm 1 on the paper's Appendix-A preset ({}{})",
            self.mode(),
            if quick { ", quick" } else { "" }
        )
    }
}
