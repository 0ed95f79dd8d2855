//! `.npy` models written by NumPy itself (tests/data/npy/make.py): C and Fortran order,
//! big-endian floats, integer and boolean arrays all read as the same model.

use std::path::PathBuf;

use rrl::model::npy::{read_array, read_dir, write_array};
use rrl::model::Sense;

fn folder(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/npy")
        .join(name)
}

/// The numbers make.py saved.
const P: [[[f64; 3]; 2]; 3] = [
    [[0.5, 0.5, 0.0], [0.0, 0.25, 0.75]],
    [[1.0, 0.0, 0.0], [0.125, 0.375, 0.5]],
    [[0.0, 0.0, 1.0], [0.5, 0.0, 0.5]],
];
const C: [[f64; 2]; 3] = [[1.0, 2.0], [0.0, -3.0], [4.0, 0.5]];

/// The kernel is `P` (an action a state does not offer stays put, the model's convention).
fn check_kernel(m: &rrl::model::Mdp) {
    let dense = m.kernel().to_dense();
    for s in 0..3 {
        for a in 0..2 {
            for t in 0..3 {
                let want = if m.is_available(s, a) {
                    P[s][a][t]
                } else {
                    f64::from(u8::from(t == s))
                };
                assert_eq!(dense[(s * 2 + a) * 3 + t], want, "({s}, {a}, {t})");
            }
        }
    }
}

#[test]
fn numpy_layouts_and_dtypes_read_alike() {
    for name in ["c-order-f8", "fortran-order", "big-endian", "unsigned-mask"] {
        let m = read_dir(&folder(name), 0.9).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(
            (m.n_states(), m.n_actions(), m.sense()),
            (3, 2, Sense::Cost)
        );
        check_kernel(&m);
        for (s, row) in C.iter().enumerate() {
            for (a, &c) in row.iter().enumerate() {
                if m.is_available(s, a) {
                    assert_eq!(m.cost()[s * 2 + a], c, "{name} ({s}, {a})");
                }
            }
        }
        assert_eq!(m.is_available(1, 1), name != "unsigned-mask", "{name}");
    }
    // float32 transitions, int16 rewards, a bool mask.
    let m = read_dir(&folder("integers-and-mask"), 0.9).unwrap();
    assert_eq!(m.sense(), Sense::Reward);
    check_kernel(&m);
    assert!(!m.is_available(1, 1));
    // Rewards are kept as costs with the sign flipped (SPEC §1).
    assert_eq!(m.cost()[0], -1.0);
    assert_eq!(m.cost()[5], -7.0);
}

#[test]
fn written_arrays_read_back_and_bad_sizes_are_refused() {
    let data: Vec<f64> = (0..24).map(|i| i as f64 * 0.5 - 3.0).collect();
    let bytes = write_array(&[2, 3, 4], &data);
    let a = read_array(&bytes, "x.npy").unwrap();
    assert_eq!(a.shape, vec![2, 3, 4]);
    assert_eq!(a.data, data);
    // A header that claims more values than the file holds: an error, not an allocation.
    let at = bytes.windows(9).position(|w| w == b"(2, 3, 4,").unwrap();
    let mut more = bytes.clone();
    more[at..at + 9].copy_from_slice(b"(9, 9, 9,");
    let e = read_array(&more, "x.npy").err().unwrap().to_string();
    assert!(e.contains("x.npy") && e.contains("bytes"), "{e}");
    let mut header =
        "{'descr': '<f8', 'fortran_order': False, 'shape': (99999999999, 99999999999), }"
            .to_string();
    while !(10 + header.len() + 1).is_multiple_of(64) {
        header.push(' ');
    }
    header.push('\n');
    let mut huge = b"\x93NUMPY\x01\x00".to_vec();
    huge.extend_from_slice(&(header.len() as u16).to_le_bytes());
    huge.extend_from_slice(header.as_bytes());
    let e = read_array(&huge, "h.npy").err().unwrap().to_string();
    assert!(e.contains("h.npy") && e.contains("too large"), "{e}");
    let e = read_array(b"not numpy", "y.npy").err().unwrap().to_string();
    assert!(e.contains("y.npy"), "{e}");
}
