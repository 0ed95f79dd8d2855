//! The built-in benchmark cases of `rrl bench` and `rrl bench --scale`: what runs, on which
//! seeded instances. The command line times them and prints.

use crate::ambiguity::{build, Radius, Support};
use crate::model::generators::garnet;
use crate::problem::{
    AlgorithmName, AmbiguitySpec, ProblemSpec, SetKind, Source, UtilityKind, UtilitySpec,
};
use crate::robust::{Nature, RobustMdp};
use crate::solve::robust_dp::{self, DpMethod, DpSettings};

/// One timed case: a name and a run that returns a note on what it found.
pub struct Case {
    /// What runs on which instance.
    pub name: String,
    run: Box<dyn Fn() -> String>,
}

impl Case {
    /// Runs the case once; returns its note (status, iterations, ...).
    pub fn run(&self) -> String {
        (self.run)()
    }
}

/// The cases of `rrl bench`: robust DP on seeded Garnet models and the paper's preset
/// (smaller instances when `quick`).
pub fn cases(quick: bool) -> Vec<Case> {
    let sizes: &[(usize, usize, usize)] = if quick {
        &[(50, 20, 50)]
    } else {
        &[(100, 100, 100), (1000, 10, 10)]
    };
    let mut out = Vec::new();
    for &(ns, na, b) in sizes {
        for (set, method) in [
            ("s-rect-l1", DpMethod::PartialPolicyIteration),
            ("sa-rect-l1", DpMethod::PartialPolicyIteration),
            ("s-rect-l1", DpMethod::GaussSeidel),
        ] {
            let mdp = garnet(ns, na, b, 0.99, 1);
            let s = build(
                set,
                mdp.kernel(),
                &Radius::Scalar(0.1),
                Support::Nominal,
                0.0,
            )
            .expect("a valid set");
            out.push(Case {
                name: format!(
                    "garnet {ns}x{na} ({b} next), {set} 0.1, {:<11}",
                    method.name()
                ),
                run: Box::new(move || {
                    match robust_dp::solve(
                        RobustMdp::new(&mdp, s.as_ref(), Nature::Adversarial),
                        DpSettings {
                            method,
                            tolerance: 1e-6,
                            ..DpSettings::default()
                        },
                    ) {
                        Ok(r) => format!(
                            "{:?}, {} iterations, bound {:.1e}",
                            r.status, r.iterations, r.error_bound
                        ),
                        Err(e) => format!("failed: {e}"),
                    }
                }),
            });
        }
    }
    let mut preset = crate::preset::PaperAppendixA::new();
    if quick {
        preset = preset.quick();
    }
    out.push(Case {
        name: format!(
            "paper-appendix-a algorithm1{}",
            if quick { " (quick)" } else { "" }
        ),
        run: Box::new(move || {
            let alg = crate::solve::Algorithm1::new(
                &preset.problem,
                &preset.set,
                preset.settings.clone(),
                preset.theta0.clone(),
                preset.xi0.clone(),
            );
            match alg.and_then(|a| crate::solve::run(a, &mut [], Default::default())) {
                Ok(r) => format!("{} sampled transitions", r.samples),
                Err(e) => format!("failed: {e}"),
            }
        }),
    });
    out
}

/// What a scaling case runs: a solve, or the evaluation or certificate of the uniform policy.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ScaleCommand {
    /// `rrl solve`.
    Solve,
    /// `rrl evaluate --policy uniform`.
    Evaluate,
    /// `rrl certify --policy uniform`.
    Certify,
}

impl ScaleCommand {
    /// The subcommand's name.
    pub fn name(self) -> &'static str {
        match self {
            ScaleCommand::Solve => "solve",
            ScaleCommand::Evaluate => "evaluate",
            ScaleCommand::Certify => "certify",
        }
    }
}

/// One case of `rrl bench --scale`.
pub struct ScaleCase {
    /// What runs.
    pub name: &'static str,
    /// Which command.
    pub command: ScaleCommand,
    ambiguity: SetKind,
    utility: Option<UtilityKind>,
    algorithm: Option<AlgorithmName>,
}

impl ScaleCase {
    /// The case's problem on a Garnet model with `states` states, 4 actions, 10 next states,
    /// γ = 0.99, seed 1.
    pub fn spec(&self, states: usize) -> ProblemSpec {
        let mut spec = ProblemSpec::new(Source::Garnet {
            states,
            actions: 4,
            branching: Some(10),
            seed: 1,
        })
        .with_gamma(0.99);
        spec.ambiguity = AmbiguitySpec {
            set: self.ambiguity,
            radius: Radius::Scalar(if self.ambiguity == SetKind::None {
                0.0
            } else {
                0.1
            }),
            support: if self.ambiguity == SetKind::None {
                Support::Full
            } else {
                Support::Nominal
            },
            floor: 0.0,
        };
        if let Some(u) = &self.utility {
            spec.utility = UtilitySpec {
                occupancy: crate::eval::OccupancyMode::Normalized,
                kind: u.clone(),
            };
        }
        spec.solver.algorithm = self.algorithm.map(AlgorithmName::default_settings);
        spec
    }
}

/// The cases of `rrl bench --scale`: every command on Garnet models of growing size.
pub fn scale_cases() -> Vec<ScaleCase> {
    let entropy = || Some(UtilityKind::StateEntropy {});
    vec![
        ScaleCase {
            name: "solve ppi, s-rect-l1 0.1",
            command: ScaleCommand::Solve,
            ambiguity: SetKind::SRectL1,
            utility: None,
            algorithm: Some(AlgorithmName::Ppi),
        },
        ScaleCase {
            name: "evaluate linear, set none",
            command: ScaleCommand::Evaluate,
            ambiguity: SetKind::None,
            utility: None,
            algorithm: None,
        },
        ScaleCase {
            name: "certify uniform, s-rect-l1 0.1",
            command: ScaleCommand::Certify,
            ambiguity: SetKind::SRectL1,
            utility: None,
            algorithm: None,
        },
        ScaleCase {
            name: "certify uniform, state entropy, s-rect-l1 0.1",
            command: ScaleCommand::Certify,
            ambiguity: SetKind::SRectL1,
            utility: entropy(),
            algorithm: None,
        },
        ScaleCase {
            name: "solve algorithm1 (paper defaults), state entropy",
            command: ScaleCommand::Solve,
            ambiguity: SetKind::SRectL1,
            utility: entropy(),
            algorithm: Some(AlgorithmName::Algorithm1),
        },
        ScaleCase {
            name: "solve algorithm2 (k = 5000), state entropy",
            command: ScaleCommand::Solve,
            ambiguity: SetKind::SRectL1,
            utility: entropy(),
            algorithm: Some(AlgorithmName::Algorithm2),
        },
    ]
}
