//! Built-in experiments: the paper's Appendix-A preset (SPEC §7).

use std::sync::Arc;

use crate::ambiguity::{AmbiguitySet, L2Ball, Radius, Support};
use crate::eval::{EvalSettings, Problem};
use crate::kernel::DirectKernel;
use crate::model::{generators, Mdp};
use crate::policy::{Direct, PolicyParameterization};
use crate::solve::algorithm1::{Algorithm1Settings, GradientMode, Group};
use crate::utility::{Shape, StateEntropy};

/// The paper's experiment: 10 states, 5 actions, γ = 0.95, uniform ρ, direct policy and kernel,
/// `s-rect-l2` radius 0.01 around the shipped nominal kernel, state-entropy utility,
/// `θ_0` uniform, `ξ_0 = ξ⁰`, and the paper's Algorithm-1 settings.
pub struct PaperAppendixA {
    pub mdp: Mdp,
    pub set: L2Ball,
    pub problem: Problem,
    pub settings: Algorithm1Settings,
    pub theta0: Vec<f64>,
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

impl Default for PaperAppendixA {
    fn default() -> Self {
        Self::new()
    }
}
