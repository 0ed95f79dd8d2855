//! CRAAM CSV models: `idstatefrom,idaction,idstateto,probability,reward`, 0-based, header
//! optional. Every listed row enters the pattern, even one with probability 0 (SPEC §3).

use crate::model::{Mdp, MdpBuilder, ModelError, Sense};

/// A CRAAM file that could not be read; `line` is 1-based.
#[derive(Debug, thiserror::Error)]
pub enum CraamError {
    #[error("line {line}: {message}")]
    /// Line `line`: `message`.
    Parse {
        /// The line (1-based).
        line: usize,
        /// What is wrong.
        message: String,
    },
    #[error("the file has no transitions")]
    /// The file has no transitions.
    Empty,
    #[error(transparent)]
    /// The rows do not make a valid model.
    Model(#[from] ModelError),
    #[error("reading: {0}")]
    /// The text could not be read.
    Io(std::io::Error),
}

/// One transition line: indices `s, a, t` (each below 2^32, as every model's), probability and
/// reward.
#[derive(Clone, Copy, Debug)]
struct Row {
    s: u32,
    a: u32,
    t: u32,
    p: f64,
    r: f64,
}

/// Parses CRAAM CSV text into a reward-sense MDP with the given discount and uniform initial
/// distribution: [`read`] on the text's bytes.
pub fn parse(text: &str, gamma: f64) -> Result<Mdp, CraamError> {
    read(text.as_bytes(), gamma)
}

/// Reads a CRAAM CSV model from `reader` (a file: no need to buffer it) into a reward-sense MDP
/// with the given discount and uniform initial distribution.
///
/// The text is read in blocks of 8 MiB, each parsed in parallel in chunks of whole lines; only
/// the parsed rows are kept, never the whole text. Lines must be UTF-8; one longer than 512 MiB
/// is refused.
pub fn read(reader: impl std::io::Read, gamma: f64) -> Result<Mdp, CraamError> {
    read_in_blocks(reader, gamma, READ_BLOCK)
}

/// [`read`] with blocks of `block_bytes` bytes.
fn read_in_blocks(
    mut reader: impl std::io::Read,
    gamma: f64,
    block_bytes: usize,
) -> Result<Mdp, CraamError> {
    use rayon::prelude::*;
    use std::io::Read;
    let mut parsed: Vec<Chunk> = Vec::new();
    // Lines in the chunks parsed so far: a chunk's error names its line in the whole file.
    let mut before = 0;
    let mut block: Vec<u8> = Vec::new();
    loop {
        // The unfinished line of the last block comes first.
        let carried = block.len();
        let got = (&mut reader)
            .take(block_bytes as u64)
            .read_to_end(&mut block)
            .map_err(CraamError::Io)?;
        let eof = got < block_bytes;
        let end = if eof {
            block.len()
        } else {
            block.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1)
        };
        if end == 0 && !eof && carried + got > 64 * block_bytes {
            return Err(CraamError::Parse {
                line: before + 1,
                message: format!("no line end within {} bytes", carried + got),
            });
        }
        // Chunks of about PARSE_CHUNK bytes ending at line ends.
        let whole = &block[..end];
        let chunk_bytes = PARSE_CHUNK.min(block_bytes);
        let mut chunks = Vec::new();
        let mut start = 0;
        while start < whole.len() {
            let mut stop = (start + chunk_bytes).min(whole.len());
            while stop < whole.len() && whole[stop - 1] != b'\n' {
                stop += 1;
            }
            chunks.push(&whole[start..stop]);
            start = stop;
        }
        // Only the file's first line may be a header.
        let first = parsed.is_empty();
        let parts: Vec<Result<Chunk, (usize, String)>> = chunks
            .par_iter()
            .enumerate()
            .map(|(i, c)| parse_lines(c, first && i == 0))
            .collect();
        for part in parts {
            match part {
                Ok(chunk) => {
                    before += chunk.lines;
                    parsed.push(chunk);
                }
                Err((line, message)) => {
                    return Err(CraamError::Parse {
                        line: before + line,
                        message,
                    })
                }
            }
        }
        block.drain(..end);
        if eof {
            break;
        }
    }
    drop(block);
    build(parsed, gamma)
}

/// Bytes read per block by [`read`].
const READ_BLOCK: usize = 8 << 20;

/// Bytes per parallel parsing chunk.
const PARSE_CHUNK: usize = 1 << 20;

/// The model of the parsed chunks (in file order).
fn build(parsed: Vec<Chunk>, gamma: f64) -> Result<Mdp, CraamError> {
    let n_rows: usize = parsed.iter().map(|c| c.rows.len()).sum();
    if n_rows == 0 {
        return Err(CraamError::Empty);
    }
    let max_state = parsed.iter().map(|c| c.max_state.0).max().unwrap_or(0);
    let max_action = parsed.iter().map(|c| c.max_action.0).max().unwrap_or(0);
    let (n_states, n_actions) = (
        (max_state as usize).saturating_add(1),
        (max_action as usize).saturating_add(1),
    );
    let built = MdpBuilder::with_capacity(n_states, n_actions, Sense::Reward, n_rows as u64);
    let mut b = match built {
        Ok(b) => b.gamma(gamma),
        Err(e) => {
            // The sizes come from the largest indices: name the first line that holds the
            // larger of the two.
            let mut before = 0;
            let mut line = 0;
            for c in &parsed {
                let (value, at) = if max_state >= max_action {
                    (max_state, c.max_state)
                } else {
                    (max_action, c.max_action)
                };
                // A chunk without rows holds no index (line 0).
                if at.0 == value && at.1 > 0 {
                    line = before + at.1;
                    break;
                }
                before += c.lines;
            }
            return Err(CraamError::Parse {
                line,
                message: format!(
                    "largest state index {max_state}, largest action index {max_action}: {e}"
                ),
            });
        }
    };
    // Chunk by chunk and by value: each chunk's rows are freed once they are in the builder.
    for chunk in parsed {
        for Row { s, a, t, p, r } in chunk.rows {
            b.add_transition_with_cost(s as usize, a as usize, t as usize, p, r);
        }
    }
    Ok(b.build()?)
}

/// The rows of one chunk of whole lines, with its number of lines and its largest state
/// (`s` or `t`) and action indices, each with the first line (in the chunk, 1-based) that
/// holds it.
struct Chunk {
    rows: Vec<Row>,
    lines: usize,
    max_state: (u32, usize),
    max_action: (u32, usize),
}

/// The rows of `text`, a chunk of whole lines (`first`: the file's first chunk, whose first
/// line may be the header); an error gives its line within the chunk (1-based) and message.
///
/// Most lines take a byte-level path: five comma-separated fields, plain digits for the
/// indices and plain decimals for the numbers. Anything else (the header, signs other than
/// a number's minus, exponents, long mantissas, non-ASCII text, a malformed line) goes to
/// [`parse_line`], which reads it with the standard library's parsers and words the errors;
/// the fast path gives a row only where it equals what that one would give.
fn parse_lines(text: &[u8], first: bool) -> Result<Chunk, (usize, String)> {
    // The lines up to the first one that is not UTF-8, and that one's number.
    let (text, bad_line) = match std::str::from_utf8(text) {
        Ok(t) => (t, None),
        Err(e) => {
            let start = text[..e.valid_up_to()]
                .iter()
                .rposition(|&b| b == b'\n')
                .map_or(0, |i| i + 1);
            let valid = std::str::from_utf8(&text[..start]).expect("valid up to here");
            (
                valid,
                Some(1 + valid.bytes().filter(|&b| b == b'\n').count()),
            )
        }
    };
    let mut rows = Vec::with_capacity(text.len() / 24);
    let mut lines = 0;
    let (mut max_state, mut max_action) = ((0, 0), (0, 0));
    for (i, raw) in text.lines().enumerate() {
        lines = i + 1;
        let before = rows.len();
        match fast_row(raw.as_bytes()) {
            Some(row) if !(first && i == 0) => rows.push(row),
            _ => parse_line(raw, first && i == 0, &mut rows).map_err(|m| (i + 1, m))?,
        }
        if let Some(r) = rows.get(before) {
            let state = r.s.max(r.t);
            if state > max_state.0 || max_state.1 == 0 {
                max_state = (state, i + 1);
            }
            if r.a > max_action.0 || max_action.1 == 0 {
                max_action = (r.a, i + 1);
            }
        }
    }
    if let Some(line) = bad_line {
        return Err((line, "not UTF-8 text".into()));
    }
    Ok(Chunk {
        rows,
        lines,
        max_state,
        max_action,
    })
}

/// Whitespace as `str::trim` sees it, for ASCII bytes.
fn is_space(b: u8) -> bool {
    matches!(b, b' ' | b'\t' | b'\n' | 0x0b | 0x0c | b'\r')
}

/// A line of five fields `s,a,t,p,r` with plain digits and decimals, read in one pass, or
/// `None`.
fn fast_row(line: &[u8]) -> Option<Row> {
    let mut at = 0;
    let s = fast_index(line, &mut at)?;
    let a = fast_index(line, &mut at)?;
    let t = fast_index(line, &mut at)?;
    let p = fast_number(line, &mut at, false)?;
    let r = fast_number(line, &mut at, true)?;
    Some(Row { s, a, t, p, r })
}

/// Skips whitespace.
fn fast_space(line: &[u8], at: &mut usize) {
    while line.get(*at).is_some_and(|&b| is_space(b)) {
        *at += 1;
    }
}

/// Skips whitespace, then the field's separator: a comma, or the line's end for the last.
fn fast_end(line: &[u8], at: &mut usize, last: bool) -> Option<()> {
    fast_space(line, at);
    match line.get(*at) {
        None if last => Some(()),
        Some(b',') if !last => {
            *at += 1;
            Some(())
        }
        _ => None,
    }
}

/// The plain digits starting at `at` (19 at most) as an integer, and how many there are.
fn fast_digits(line: &[u8], at: &mut usize) -> (u64, usize) {
    let rest = line.get(*at..).unwrap_or_default();
    let mut v: u64 = 0;
    let mut n = 0;
    for &b in rest.iter().take(19) {
        let d = b.wrapping_sub(b'0');
        if d > 9 {
            break;
        }
        // 19 digits stay below 2^64: no overflow to check.
        v = v.wrapping_mul(10).wrapping_add(u64::from(d));
        n += 1;
    }
    *at += n;
    (v, n)
}

/// A field of plain digits below 2^32, as `usize::from_str` reads it (a 20th digit stops
/// [`fast_digits`] short of the field's end, and the line goes to the slow path).
fn fast_index(line: &[u8], at: &mut usize) -> Option<u32> {
    fast_space(line, at);
    let (v, n) = fast_digits(line, at);
    if n == 0 {
        return None;
    }
    fast_end(line, at, false)?;
    u32::try_from(v).ok()
}

/// A field `-?digits(.digits)?` whose digits make an integer `m ≤ 2^53` with at most 18 in
/// all: `m / 10^k` is then one correctly rounded division of two exact doubles, the value
/// `f64::from_str` gives (its own fast path).
fn fast_number(line: &[u8], at: &mut usize, last: bool) -> Option<f64> {
    const POW10: [f64; 19] = [
        1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13, 1e14, 1e15, 1e16,
        1e17, 1e18,
    ];
    fast_space(line, at);
    let negative = line.get(*at) == Some(&b'-');
    if negative {
        *at += 1;
    }
    let (int, n_int) = fast_digits(line, at);
    if n_int == 0 {
        return None;
    }
    let (mut m, mut n_frac) = (int, 0);
    if line.get(*at) == Some(&b'.') {
        *at += 1;
        let (frac, n) = fast_digits(line, at);
        if n == 0 || n_int + n > 18 {
            return None;
        }
        // At most 18 digits in all: below 10^18.
        m = int.wrapping_mul(10u64.pow(n as u32)).wrapping_add(frac);
        n_frac = n;
    } else if n_int > 18 {
        return None;
    }
    fast_end(line, at, last)?;
    if m > 1 << 53 {
        return None;
    }
    let v = m as f64 / POW10[n_frac];
    Some(if negative { -v } else { v })
}

/// One line read by the standard library's parsers, with its errors worded; the header
/// (`id…` on line 1) and blank lines add no row.
fn parse_line(raw: &str, header: bool, rows: &mut Vec<Row>) -> Result<(), String> {
    let l = raw.trim();
    if l.is_empty() {
        return Ok(());
    }
    let mut fields = [""; 5];
    let mut count = 0;
    for f in l.split(',') {
        if count < 5 {
            fields[count] = f.trim();
        }
        count += 1;
    }
    if header && fields[..count.min(5)].iter().any(|f| f.starts_with("id")) {
        if l.split(',').any(|f| f.trim() == "idoutcome") {
            return Err(
                "column idoutcome: outcome-based (robust) CRAAM files are not supported; \
                 give plain MDP rows idstatefrom,idaction,idstateto,probability,reward"
                    .into(),
            );
        }
        return Ok(());
    }
    if count != 5 {
        return Err(format!(
            "expected 5 fields (idstatefrom,idaction,idstateto,probability,reward), got {count}"
        ));
    }
    let names = ["idstatefrom", "idaction", "idstateto"];
    let mut ids = [0u32; 3];
    for (j, name) in names.iter().enumerate() {
        let id: usize = fields[j].parse().map_err(|_| {
            format!(
                "field {name}: {:?} is not a non-negative integer",
                fields[j]
            )
        })?;
        ids[j] = u32::try_from(id).map_err(|_| {
            format!(
                "field {name}: {id} is beyond the largest index a model can have ({})",
                u32::MAX - 1
            )
        })?;
    }
    let num = |j: usize, name: &str| -> Result<f64, String> {
        fields[j]
            .parse::<f64>()
            .map_err(|_| format!("field {name}: {:?} is not a number", fields[j]))
    };
    rows.push(Row {
        s: ids[0],
        a: ids[1],
        t: ids[2],
        p: num(3, "probability")?,
        r: num(4, "reward")?,
    });
    Ok(())
}

/// Writes a model as CRAAM CSV (every pattern entry, rewards in the reward sense; a cost model
/// is written with reward = −cost). Each line carries its own transition's reward where the
/// model has costs on transitions (else the row's reward); actions a state does not offer are
/// left out, so reading the file back gives the same model.
pub fn write(mdp: &Mdp) -> String {
    use std::fmt::Write;
    let mut out = String::from("idstatefrom,idaction,idstateto,probability,reward\n");
    let p = mdp.kernel().pattern();
    let na = mdp.n_actions();
    let tc = mdp.transition_cost().map(|t| t.values());
    for s in 0..mdp.n_states() {
        for a in 0..na {
            if !mdp.is_available(s, a) {
                continue;
            }
            for k in p.row(s, a) {
                let r = -tc.map_or(mdp.cost()[s * na + a], |c| c[k]);
                let v = mdp.kernel().values()[k];
                let _ = writeln!(out, "{s},{a},{},{v:?},{r:?}", p.cols()[k]);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// What the standard library's path makes of one data line: a row, or an error.
    fn slow(line: &str) -> Result<Option<Row>, String> {
        let mut rows = Vec::new();
        parse_line(line, false, &mut rows)?;
        Ok(rows.pop())
    }

    fn same(a: Row, b: Row) -> bool {
        let bits = |r: Row| (r.s, r.a, r.t, r.p.to_bits(), r.r.to_bits());
        bits(a) == bits(b)
    }

    /// A field from pieces that the byte-level path accepts and pieces that it must leave to
    /// the standard library (signs, exponents, long digit runs, stray bytes, non-ASCII).
    fn field(rng: &mut ChaCha8Rng, index: bool) -> String {
        let digits = |rng: &mut ChaCha8Rng, n: usize| -> String {
            (0..n)
                .map(|_| char::from(b'0' + rng.random_range(0..10u8)))
                .collect()
        };
        let pieces = [
            "", " ", "\t", "-", "+", ".", "e-3", "E2", "x", "é", "\u{a0}", "inf",
        ];
        let mut f = String::new();
        if rng.random_bool(0.8) {
            // Plain: digits, maybe a fraction, maybe a minus, maybe spaces around.
            let space = [" ", "\t", ""];
            f.push_str(space[rng.random_range(0..3)]);
            if !index && rng.random_bool(0.2) {
                f.push('-');
            }
            let n = rng.random_range(1..12);
            f.push_str(&digits(rng, n));
            if !index && rng.random_bool(0.6) {
                f.push('.');
                let n = rng.random_range(1..12);
                f.push_str(&digits(rng, n));
            }
            f.push_str(space[rng.random_range(0..3)]);
        } else {
            for _ in 0..rng.random_range(0..4) {
                if rng.random_bool(0.5) {
                    f.push_str(pieces[rng.random_range(0..pieces.len())]);
                } else {
                    let n = rng.random_range(1..22);
                    f.push_str(&digits(rng, n));
                }
            }
        }
        f
    }

    /// Every line the byte-level path reads, it reads bit for bit as `str::parse` does; the
    /// lines it leaves alone include valid ones, which the slow path then reads.
    #[test]
    fn the_fast_path_reads_what_the_standard_parsers_read() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (mut fast, mut total) = (0, 0);
        for _ in 0..200_000 {
            let fields: Vec<String> = (0..[4, 5, 5, 5, 5, 6][rng.random_range(0..6)])
                .map(|i| field(&mut rng, i < 3))
                .collect();
            let line = fields.join(",");
            total += 1;
            if let Some(row) = fast_row(line.as_bytes()) {
                fast += 1;
                match slow(&line) {
                    Ok(Some(want)) => {
                        assert!(same(row, want), "{line:?}: {row:?} against {want:?}")
                    }
                    other => panic!("{line:?}: the fast path read {row:?}, the slow one {other:?}"),
                }
            }
        }
        assert!(
            fast > total / 50,
            "the fast path read {fast} of {total} lines"
        );
        // Edges: 2^53 and the integers around it, the longest mantissas, signs of zero, the
        // whitespace `trim` removes, and forms only the slow path reads.
        for number in [
            "9007199254740992",
            "9007199254740993",
            "9007199254740991",
            "0.9007199254740993",
            "-0",
            "-0.0",
            "0.1",
            "0.123456789012345678",
            "123456789012345678",
            "1234567890123456789",
            "0.000000000000000001",
            "1.",
            ".5",
            "1e5",
            "+1",
            "007",
            "-",
            "",
            "1.2.3",
            "1,",
        ] {
            for line in [
                format!("0,0,0,{number},0"),
                format!("0,0,0,1,{number}"),
                format!(" 12 ,\t3,4 , 0.5 ,{number}\r"),
                format!("{number},0,0,1,0"),
            ] {
                let want = slow(&line);
                if let Some(row) = fast_row(line.as_bytes()) {
                    assert!(
                        matches!(want, Ok(Some(w)) if same(row, w)),
                        "{line:?}: {row:?} against {want:?}"
                    );
                }
            }
        }
        let negative_zero = fast_row(b"0,0,0,1,-0").expect("plain").r;
        assert!(negative_zero == 0.0 && negative_zero.is_sign_negative());
        assert!(fast_row(b"0,0,0,1,9007199254740993").is_none());
        assert!(fast_row(b"0,0,0,1,0.1,").is_none());
    }

    /// A reader that hands out at most `piece` bytes per call.
    struct Trickle<'a> {
        text: &'a [u8],
        piece: usize,
    }

    impl std::io::Read for Trickle<'_> {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            let n = self.piece.min(buf.len()).min(self.text.len());
            buf[..n].copy_from_slice(&self.text[..n]);
            self.text = &self.text[n..];
            Ok(n)
        }
    }

    fn model_bits(m: &Mdp) -> (Vec<u32>, Vec<u64>, Vec<u64>, Vec<u64>) {
        let k = m.kernel();
        let bits = |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        (
            k.pattern().cols().to_vec(),
            bits(k.values()),
            bits(m.cost()),
            m.transition_cost().map_or(Vec::new(), |t| bits(t.values())),
        )
    }

    /// Small blocks and a reader that returns a few bytes per call give the model, and the
    /// errors' lines, of the text parsed at once.
    #[test]
    fn blocks_of_any_size_read_the_same_model_and_lines() {
        let mut text = String::from("idstatefrom,idaction,idstateto,probability,reward\n");
        for s in 0..300 {
            for t in [s, (s * 7 + 1) % 300, (s + 2) % 300] {
                text.push_str(&format!("{s},{},{t},{},{}\r\n", s % 3, 1.0 / 3.0, s + t));
            }
            if s % 50 == 0 {
                text.push_str("\n  \n");
            }
        }
        let whole = parse(&text, 0.9).unwrap();
        for (block, piece) in [(64, 5), (100, 100), (1000, 7), (1 << 16, 1 << 16)] {
            let m = read_in_blocks(
                Trickle {
                    text: text.as_bytes(),
                    piece,
                },
                0.9,
                block,
            )
            .unwrap();
            assert_eq!(
                model_bits(&m),
                model_bits(&whole),
                "block {block}, piece {piece}"
            );
        }
        let lines: Vec<&str> = text.lines().collect();
        let mut broken: Vec<Vec<u8>> = lines.iter().map(|l| l.as_bytes().to_vec()).collect();
        broken[700] = b"1,0,\xff,0.5,1".to_vec();
        broken[800] = b"1,0".to_vec();
        let broken = broken.join(&b'\n');
        for block in [64, 1000, 1 << 20] {
            let e = read_in_blocks(&broken[..], 0.9, block).unwrap_err();
            assert_eq!(e.to_string(), "line 701: not UTF-8 text", "block {block}");
        }
        let long = format!("0,0,0,1,0\n0,0,0,0,{}\n", "0".repeat(2000));
        let e = read_in_blocks(long.as_bytes(), 0.9, 16).unwrap_err();
        assert!(
            e.to_string().starts_with("line 2: no line end within"),
            "{e}"
        );
    }

    #[test]
    fn indices_beyond_a_models_reach_are_refused_at_their_line() {
        let e = parse("0,0,0,1,0\n4294967296,0,0,1,0\n", 0.9).unwrap_err();
        assert_eq!(
            e.to_string(),
            "line 2: field idstatefrom: 4294967296 is beyond the largest index a model can have \
             (4294967294)"
        );
        let e = parse("0,0,0,1,0\n0,0,4294967295,1,0\n", 0.9).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("line 2: largest state index 4294967295, largest action index 0"),
            "{e}"
        );
    }
}
