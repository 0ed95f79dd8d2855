//! Built-in domains against published numbers and definitions: Sutton and Barto's grid world
//! values, gymnasium's FrozenLake dynamics (re-derived here from its documented rule, plus
//! literal rows), CRAAM's RiverSwim and machine-replacement files, the inventory model's
//! bookkeeping; and the model formats' round trips.

#![allow(clippy::needless_range_loop)]

mod common;

use rrl::ambiguity::{build, Radius, Support};
use rrl::eval::{EvalSettings, Evaluator};
use rrl::model::{craam, json as model_json, npy};
use rrl::model::{domains, Mdp, Sense};
use rrl::robust::{Nature, RobustMdp};
use rrl::solve::robust_dp::{solve, DpSettings};
use rrl::utility::{Linear, Shape};

fn values_of(mdp: &Mdp, pi: &[f64]) -> Vec<f64> {
    let mut ev = Evaluator::new(
        Shape::new(mdp.n_states(), mdp.n_actions()),
        EvalSettings::default(),
    );
    let lin = Linear::new(mdp.cost().to_vec());
    let e = ev
        .evaluate(mdp.gamma(), mdp.initial(), mdp.kernel(), pi, &lin)
        .unwrap();
    e.v.iter().map(|&x| mdp.to_model_sense(x)).collect()
}

fn optimal(mdp: &Mdp) -> Vec<f64> {
    let set = build(
        "none",
        mdp.kernel(),
        &Radius::Scalar(0.0),
        Support::Nominal,
        0.0,
    )
    .unwrap();
    let s = DpSettings {
        tolerance: 1e-10,
        ..DpSettings::default()
    };
    solve(RobustMdp::new(mdp, set.as_ref(), Nature::Adversarial), s)
        .unwrap()
        .values
}

#[test]
fn grid_world_matches_sutton_and_barto() {
    let mdp = domains::grid_world(0.9).unwrap();
    let v = values_of(&mdp, &vec![0.25; 100]);
    // Figure 3.2: A = 8.8, B = 5.3 (rounded), and the corners.
    assert_eq!(format!("{:.1}", v[1]), "8.8");
    assert_eq!(format!("{:.1}", v[3]), "5.3");
    assert_eq!(format!("{:.1}", v[0]), "3.3");
    assert_eq!(format!("{:.1}", v[20]), "-1.9");
    assert_eq!(format!("{:.1}", v[24]), "-2.0");
    let vs = optimal(&mdp);
    // Figure 3.5: V*(A) = 24.4, V*(B) = 19.4, V*(0,0) = 22.0.
    assert_eq!(format!("{:.1}", vs[1]), "24.4");
    assert_eq!(format!("{:.1}", vs[3]), "19.4");
    assert_eq!(format!("{:.1}", vs[0]), "22.0");
}

/// gymnasium's rule, re-derived: for action a the agent moves in directions (a−1)%4, a, (a+1)%4
/// with 1/3 each (LEFT=0, DOWN=1, RIGHT=2, UP=3), clamped at the edges; H and G absorb.
fn gym_row(map: &[&str], s: usize, a: usize) -> Vec<f64> {
    let (nrow, ncol) = (map.len(), map[0].len());
    let cell = |i: usize| map[i / ncol].as_bytes()[i % ncol];
    let mut row = vec![0.0; nrow * ncol];
    if matches!(cell(s), b'H' | b'G') {
        row[s] = 1.0;
        return row;
    }
    for b in [(a + 3) % 4, a, (a + 1) % 4] {
        let (mut r, mut c) = (s / ncol, s % ncol);
        match b {
            0 => c = c.saturating_sub(1),
            1 => r = (r + 1).min(nrow - 1),
            2 => c = (c + 1).min(ncol - 1),
            _ => r = r.saturating_sub(1),
        }
        row[r * ncol + c] += 1.0 / 3.0;
    }
    row
}

#[test]
fn frozen_lake_rows_match_gymnasium() {
    for map in [&domains::FROZEN_LAKE_4X4[..], &domains::FROZEN_LAKE_8X8[..]] {
        let mdp = domains::frozen_lake(map, true, 0.99).unwrap();
        let n = mdp.n_states();
        for s in 0..n {
            for a in 0..4 {
                let want = gym_row(map, s, a);
                for t in 0..n {
                    assert!(
                        (mdp.kernel().prob(s, a, t) - want[t]).abs() < 1e-15,
                        "s={s} a={a} t={t}"
                    );
                }
            }
        }
        assert_eq!(mdp.initial()[0], 1.0);
    }
    // Literal rows of gymnasium's P for 4x4: P[0][0] = {0: 2/3, 4: 1/3}; P[14][2] reaches the
    // goal 15 with 1/3 and reward 1 (expected reward 1/3).
    let mdp = domains::frozen_lake(&domains::FROZEN_LAKE_4X4, true, 0.99).unwrap();
    assert!((mdp.kernel().prob(0, 0, 0) - 2.0 / 3.0).abs() < 1e-15);
    assert!((mdp.kernel().prob(0, 0, 4) - 1.0 / 3.0).abs() < 1e-15);
    assert!((mdp.kernel().prob(14, 2, 15) - 1.0 / 3.0).abs() < 1e-15);
    assert!((mdp.to_model_sense(mdp.cost()[14 * 4 + 2]) - 1.0 / 3.0).abs() < 1e-15);
    assert_eq!(mdp.kernel().prob(5, 1, 5), 1.0); // a hole absorbs
    let det = domains::frozen_lake(&domains::FROZEN_LAKE_4X4, false, 0.99).unwrap();
    assert_eq!(det.kernel().prob(0, 2, 1), 1.0);
    assert!(domains::frozen_lake(&["SFX"], true, 0.9).is_err());
}

/// CRAAM's rcraam/tests/riverswim_mdp.csv (published).
const RIVERSWIM: &str = "idstatefrom,idaction,idstateto,probability,reward
0,0,0,1,5
0,1,0,0.7,0
0,1,1,0.3,0
1,0,0,1,0
1,1,1,0.6,0
1,1,2,0.3,0
1,1,0,0.1,0
2,0,1,1,0
2,1,2,0.6,0
2,1,3,0.3,0
2,1,1,0.1,0
3,0,2,1,0
3,1,3,0.6,0
3,1,4,0.3,0
3,1,2,0.1,0
4,0,3,1,0
4,1,4,0.6,0
4,1,5,0.3,0
4,1,3,0.1,0
5,0,4,1,0
5,1,5,0.3,10000
5,1,4,0.7,0
";

fn same_model(a: &Mdp, b: &Mdp) {
    assert_eq!((a.n_states(), a.n_actions()), (b.n_states(), b.n_actions()));
    for s in 0..a.n_states() {
        for act in 0..a.n_actions() {
            for t in 0..a.n_states() {
                assert!(
                    (a.kernel().prob(s, act, t) - b.kernel().prob(s, act, t)).abs() < 1e-12,
                    "({s},{act},{t})"
                );
            }
            let k = s * a.n_actions() + act;
            assert!(
                (a.cost()[k] - b.cost()[k]).abs() < 1e-12,
                "cost ({s},{act})"
            );
        }
    }
}

#[test]
fn river_swim_is_craams_file() {
    same_model(
        &domains::river_swim(6, 0.9).unwrap(),
        &craam::parse(RIVERSWIM, 0.9).unwrap(),
    );
}

#[test]
fn machine_replacement_matches_craams_rows() {
    let m = domains::machine_replacement(0.9).unwrap();
    // Spot rows of CRAAM's machine_replacement_mdp.csv (reward sense).
    let checks = [
        (0, 0, 1, 0.8),
        (6, 0, 7, 0.8),
        (7, 0, 7, 1.0),
        (3, 1, 9, 0.6),
        (3, 1, 8, 0.1),
        (7, 1, 7, 0.3),
        (8, 1, 9, 0.6),
        (8, 1, 8, 0.4),
        (9, 0, 0, 0.8),
        (9, 1, 9, 1.0),
    ];
    for (s, a, t, p) in checks {
        assert!(
            (m.kernel().prob(s, a, t) - p).abs() < 1e-15,
            "({s},{a},{t})"
        );
    }
    let r = |s: usize, a: usize| m.to_model_sense(m.cost()[s * 2 + a]);
    assert!((r(6, 0) - (-16.0)).abs() < 1e-12); // 0.8 × −20
    assert!((r(0, 1) - (-2.2)).abs() < 1e-12); // 0.6 × −2 + 0.1 × −10
    assert!((r(8, 1) - (-5.2)).abs() < 1e-12); // 0.6 × −2 + 0.4 × −10
    assert_eq!(m.sense(), Sense::Reward);
}

#[test]
fn inventory_bookkeeping() {
    let spec = domains::Inventory {
        capacity: 3,
        max_demand: 1,
        price: 5.0,
        unit_cost: 2.0,
        fixed_cost: 1.0,
        holding_cost: 0.5,
    };
    let m = domains::inventory(&spec, 0.9).unwrap();
    // x = 1, order 1: y = 2; demand 0 or 1 (½ each): next 2 or 1.
    assert_eq!(m.kernel().prob(1, 1, 2), 0.5);
    assert_eq!(m.kernel().prob(1, 1, 1), 0.5);
    // reward: ½(0 − 2 − 1 − 0.5·2) + ½(5 − 2 − 1 − 0.5·1) = ½(−4) + ½(1.5) = −1.25
    assert!((m.to_model_sense(m.cost()[4 + 1]) + 1.25).abs() < 1e-12);
    // Orders beyond the capacity are capped: x = 3, order 3 behaves as order 0.
    assert_eq!(m.kernel().prob(3, 3, 3), 0.5);
    assert!((m.cost()[3 * 4 + 3] - m.cost()[3 * 4]).abs() < 1e-12);
}

#[test]
fn model_formats_round_trip() {
    let m = domains::machine_replacement(0.9).unwrap();
    let j = model_json::parse(&model_json::write(&m), None).unwrap();
    same_model(&m, &j);
    assert_eq!(j.gamma(), 0.9);
    let c = craam::parse(&craam::write(&m), 0.9).unwrap();
    same_model(&m, &c);
    let dir = std::env::temp_dir().join(format!("rrl-npy-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for (name, bytes) in npy::write_dir(&m) {
        std::fs::write(dir.join(name), bytes).unwrap();
    }
    let n = npy::read_dir(&dir, 0.9).unwrap();
    same_model(&m, &n);
    assert_eq!(n.sense(), Sense::Reward);
    std::fs::remove_dir_all(&dir).unwrap();
    // A cost model stays a cost model through JSON.
    let g = common::random_mdp(3, 4, 2, 0.8);
    let gj = model_json::parse(&model_json::write(&g), None).unwrap();
    same_model(&g, &gj);
    assert_eq!(gj.sense(), Sense::Cost);
}

#[test]
fn npy_header_is_what_numpy_writes() {
    // As np.save of np.zeros((2, 3)): magic, version 1.0, header padded to 64 bytes (npyz
    // writes the shape as `(2, 3, )`, which NumPy reads).
    let b = npy::write_array(&[2, 3], &[0.0; 6]);
    assert_eq!(&b[..8], b"\x93NUMPY\x01\x00");
    let hlen = u16::from_le_bytes([b[8], b[9]]) as usize;
    assert_eq!((10 + hlen) % 64, 0);
    let header = std::str::from_utf8(&b[10..10 + hlen]).unwrap();
    assert!(header.starts_with("{'descr': '<f8', 'fortran_order': False, 'shape': (2, 3"));
    let a = npy::read_array(&b, "x.npy").unwrap();
    assert_eq!(a.shape, vec![2, 3]);
    let e = npy::read_array(b"not numpy", "bad.npy").err().unwrap();
    assert!(e.to_string().contains("bad.npy"));
}

#[test]
fn json_model_errors_name_the_field() {
    let e = model_json::parse(r#"{"gamma":0.9,"transitions":[[[1.0]]]}"#, None)
        .err()
        .unwrap();
    assert!(e.to_string().contains("cost"), "{e}");
    let e = model_json::parse(
        r#"{"gamma":0.9,"transitions":[[[0.5,0.5]],[[1.0]]],"cost":[[0],[0]]}"#,
        None,
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("(s=1, a=0)"), "{e}");
    let e = model_json::parse(r#"{"transitions":[[[1.0]]],"cost":[[0]]}"#, None)
        .err()
        .unwrap();
    assert!(e.to_string().contains("gamma"), "{e}");
}
