//! The fuzz tests' inputs: random text, and structure-aware mutations of a valid input
//! (lines deleted, duplicated, swapped or cut; numbers swapped for NaN, ±∞, huge, negative,
//! empty or very long ones; unicode, quotes, separators and very long fields inserted), so
//! that a parser's deep paths are reached and not only its first check. Shared by
//! `shared/tests/fuzz.rs` and `coordinator/tests/fuzz.rs`.
//!
//! Every run is deterministic: a fixed seed (`FETALFARM_FUZZ_SEED` to try another) and a
//! fixed count of cases per target, no failure files written. A failure prints the input,
//! shrunk, and how to run it again.
#![allow(dead_code)]

use proptest::prelude::*;
use proptest::sample::Index;
use proptest::test_runner::{Config, RngSeed, TestCaseError, TestRunner};

/// The seed of every fuzz target, unless `FETALFARM_FUZZ_SEED` gives another.
pub const SEED: u64 = 0x6665_7461_6c66_756a;

/// The seed in force.
pub fn seed() -> u64 {
    std::env::var("FETALFARM_FUZZ_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(SEED)
}

/// A runner of `cases` cases from the fixed seed, writing no failure files.
pub fn runner(cases: u32) -> TestRunner {
    TestRunner::new(Config {
        cases,
        failure_persistence: None,
        rng_seed: RngSeed::Fixed(seed()),
        max_shrink_iters: 2000,
        max_shrink_time: 20_000,
        ..Config::default()
    })
}

/// Runs `test` on `cases` inputs of `strategy`, and on a failure panics with the shrunk
/// input and the command that runs the target again.
pub fn fuzz<S: Strategy>(
    name: &str,
    cases: u32,
    strategy: S,
    test: impl Fn(S::Value) -> Result<(), TestCaseError>,
) where
    S::Value: std::fmt::Debug,
{
    let started = std::time::Instant::now();
    let mut r = runner(cases);
    if let Err(e) = r.run(&strategy, test) {
        panic!(
            "fuzz target `{name}` failed: {e}\nreplay: FETALFARM_FUZZ_SEED={} cargo test \
             --workspace --release --test fuzz -- {name} --exact (the seed and the count of \
             {cases} cases fix every input)",
            seed()
        );
    }
    eprintln!(
        "fuzz {name}: {cases} cases in {:.2} s (seed {})",
        started.elapsed().as_secs_f64(),
        seed()
    );
}

/// Fails the case with `msg` unless `cond`.
macro_rules! check {
    ($cond:expr, $($msg:tt)+) => {{
        let ok: bool = $cond;
        if !ok {
            return Err(proptest::test_runner::TestCaseError::fail(format!($($msg)+)));
        }
    }};
}

/// Numbers that parsers get wrong: not numbers, infinities, beyond f64, negative, zero,
/// subnormal, empty, in other notations.
pub const HOSTILE_NUMBERS: &[&str] = &[
    "NaN",
    "nan",
    "-nan",
    "inf",
    "-inf",
    "+inf",
    "infinity",
    "1e309",
    "-1e309",
    "1.7976931348623157e308",
    "-1.7976931348623157e308",
    "1e300",
    "-1e300",
    "4.9e-324",
    "1e-320",
    "0",
    "-0",
    "0.0",
    "-1",
    "-0.5",
    "1",
    "2",
    "0.5",
    "1000000",
    "18446744073709551615",
    "18446744073709551616",
    "-9223372036854775808",
    "9223372036854775807",
    "4294967295",
    "4294967296",
    "99999999999999999999999999999",
    "",
    " ",
    "0x10",
    "1_000",
    "1e",
    "e5",
    ".",
    "-",
    "+",
    "1.2.3",
    "١٢٣",
    "true",
    "\"1\"",
    "[1, 2]",
    "{}",
];

/// Text to insert: unicode, control characters, quotes and the separators of TOML and CSV.
pub const HOSTILE_TEXT: &[&str] = &[
    "σ", "é", "\u{feff}", "\u{200b}", "\u{202e}", "𝄞", "\u{0}", "\u{7f}", "\r", "\n", "\r\n", "\t",
    "\"", "'", "\"\"\"", "\\", ",", ",,", "#", "=", "[", "]", "[[", "]]", "{", "}", ".", " ", "t",
    "value", "\u{fffd}",
];

/// One change to a text.
#[derive(Debug, Clone)]
pub enum Mutation {
    DeleteLine(Index),
    DuplicateLine(Index),
    SwapLines(Index, Index),
    /// The lines after this one are cut.
    Truncate(Index),
    /// The text is cut at this character.
    CutAt(Index),
    /// A number of the text becomes another.
    Number(Index, String),
    /// A word (a run of letters, digits and `_`) of the text becomes another.
    Word(Index, String),
    /// Inserted at a character.
    Insert(Index, String),
    /// Inserted at the start of a line.
    InsertLine(Index, String),
    /// A line made very long (its last character repeated).
    Lengthen(Index, usize),
    /// A character removed.
    DeleteChar(Index),
    /// The first number of the last line that has one becomes another (the end of a
    /// series: its span).
    LastNumber(String),
}

fn number() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => proptest::sample::select(HOSTILE_NUMBERS).prop_map(str::to_string),
        2 => any::<f64>().prop_map(|v| format!("{v}")),
        1 => any::<i64>().prop_map(|v| v.to_string()),
        1 => (1usize..3000).prop_map(|n| "9".repeat(n)),
        1 => (1usize..400).prop_map(|n| format!("0.{}1", "0".repeat(n))),
    ]
}

/// Random text: any characters, or mostly those of TOML and CSV.
pub fn text() -> impl Strategy<Value = String> {
    prop_oneof![
        1 => any::<String>(),
        1 => proptest::collection::vec(any::<u8>(), 0..200)
            .prop_map(|b| String::from_utf8_lossy(&b).into_owned()),
        2 => "[a-zA-Z0-9_ =,.\\[\\]\"'#\n\r\t+-]{0,300}",
        1 => proptest::collection::vec(insertion(), 0..40).prop_map(|v| v.concat()),
    ]
}

fn insertion() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => proptest::sample::select(HOSTILE_TEXT).prop_map(str::to_string),
        2 => number(),
        1 => any::<String>(),
        1 => (1usize..20_000, any::<char>()).prop_map(|(n, c)| c.to_string().repeat(n)),
    ]
}

fn word() -> impl Strategy<Value = String> {
    prop_oneof![
        3 => "[a-zA-Z_][a-zA-Z0-9_]{0,12}",
        1 => proptest::sample::select(HOSTILE_TEXT).prop_map(str::to_string),
        1 => number(),
        1 => (1usize..5000).prop_map(|n| "x".repeat(n)),
        1 => Just(String::new()),
    ]
}

pub fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        2 => any::<Index>().prop_map(Mutation::DeleteLine),
        2 => any::<Index>().prop_map(Mutation::DuplicateLine),
        1 => (any::<Index>(), any::<Index>()).prop_map(|(a, b)| Mutation::SwapLines(a, b)),
        1 => any::<Index>().prop_map(Mutation::Truncate),
        1 => any::<Index>().prop_map(Mutation::CutAt),
        6 => (any::<Index>(), number()).prop_map(|(i, n)| Mutation::Number(i, n)),
        2 => (any::<Index>(), word()).prop_map(|(i, w)| Mutation::Word(i, w)),
        3 => (any::<Index>(), insertion()).prop_map(|(i, s)| Mutation::Insert(i, s)),
        1 => (any::<Index>(), insertion()).prop_map(|(i, s)| Mutation::InsertLine(i, s)),
        1 => (any::<Index>(), 1usize..60_000).prop_map(|(i, n)| Mutation::Lengthen(i, n)),
        1 => any::<Index>().prop_map(Mutation::DeleteChar),
        1 => number().prop_map(Mutation::LastNumber),
    ]
}

/// Byte ranges of the numbers in `s`: a digit, with the sign, digits, `.`, `e` and sign
/// around it.
fn numbers(s: &str) -> Vec<(usize, usize)> {
    let b = s.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        let starts = b[i].is_ascii_digit()
            || ((b[i] == b'-' || b[i] == b'+' || b[i] == b'.')
                && b.get(i + 1).is_some_and(u8::is_ascii_digit));
        let in_word = i > 0 && (b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'_');
        if starts && !in_word {
            let start = i;
            i += 1;
            while i < b.len() {
                let c = b[i];
                let exp_sign = (c == b'-' || c == b'+') && matches!(b[i - 1], b'e' | b'E');
                if c.is_ascii_digit() || c == b'.' || c == b'e' || c == b'E' || exp_sign {
                    i += 1;
                } else {
                    break;
                }
            }
            out.push((start, i));
        } else {
            i += 1;
        }
    }
    out
}

/// Byte ranges of the words in `s` (runs of ASCII letters, digits and `_`).
fn words(s: &str) -> Vec<(usize, usize)> {
    let b = s.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        if b[i].is_ascii_alphanumeric() || b[i] == b'_' {
            let start = i;
            while i < b.len() && (b[i].is_ascii_alphanumeric() || b[i] == b'_') {
                i += 1;
            }
            out.push((start, i));
        } else {
            i += 1;
        }
    }
    out
}

/// The byte offset of the character `idx` picks.
fn char_at(s: &str, idx: &Index) -> usize {
    let n = s.chars().count();
    if n == 0 {
        return 0;
    }
    s.char_indices()
        .nth(idx.index(n + 1))
        .map_or(s.len(), |(i, _)| i)
}

/// `text` with `m` applied.
pub fn apply(text: &str, m: &Mutation) -> String {
    let mut lines: Vec<String> = text.split('\n').map(str::to_string).collect();
    let n = lines.len();
    let join = |l: Vec<String>| l.join("\n");
    match m {
        Mutation::DeleteLine(i) => {
            lines.remove(i.index(n));
            join(lines)
        }
        Mutation::DuplicateLine(i) => {
            let k = i.index(n);
            let l = lines[k].clone();
            lines.insert(k, l);
            join(lines)
        }
        Mutation::SwapLines(a, b) => {
            lines.swap(a.index(n), b.index(n));
            join(lines)
        }
        Mutation::Truncate(i) => {
            lines.truncate(i.index(n) + 1);
            join(lines)
        }
        Mutation::CutAt(i) => text[..char_at(text, i)].to_string(),
        Mutation::Number(i, to) => {
            let spans = numbers(text);
            if spans.is_empty() {
                return format!("{text}{to}");
            }
            let (a, b) = spans[i.index(spans.len())];
            format!("{}{to}{}", &text[..a], &text[b..])
        }
        Mutation::Word(i, to) => {
            let spans = words(text);
            if spans.is_empty() {
                return format!("{to}{text}");
            }
            let (a, b) = spans[i.index(spans.len())];
            format!("{}{to}{}", &text[..a], &text[b..])
        }
        Mutation::Insert(i, s) => {
            let at = char_at(text, i);
            format!("{}{s}{}", &text[..at], &text[at..])
        }
        Mutation::InsertLine(i, s) => {
            lines.insert(i.index(n + 1), s.clone());
            join(lines)
        }
        Mutation::Lengthen(i, len) => {
            let k = i.index(n);
            let c = lines[k].chars().last().unwrap_or('x');
            lines[k].extend(std::iter::repeat_n(c, *len));
            join(lines)
        }
        Mutation::LastNumber(to) => match numbers(text).into_iter().rev().find(|&(a, _)| {
            let line = text[..a].rfind('\n').map_or(0, |l| l + 1);
            !text[line..a].contains(|c: char| c.is_ascii_digit())
        }) {
            Some((a, b)) => format!("{}{to}{}", &text[..a], &text[b..]),
            None => format!("{text}{to}"),
        },
        Mutation::DeleteChar(i) => {
            let at = char_at(text, i);
            let mut s = text.to_string();
            if at < s.len() {
                s.remove(at);
            }
            s
        }
    }
}

/// `base` (one of them) under one to `max` mutations, as (base index, the text).
pub fn mutated(bases: Vec<String>, max: usize) -> impl Strategy<Value = (usize, String)> {
    let n = bases.len();
    (0..n, proptest::collection::vec(mutation(), 1..=max)).prop_map(move |(k, ms)| {
        let text = ms.iter().fold(bases[k].clone(), |t, m| apply(&t, m));
        (k, text)
    })
}

/// `base` under one to `max` mutations, or random text one time in `random_one_in`.
pub fn input(bases: Vec<String>, max: usize, random_one_in: u32) -> impl Strategy<Value = String> {
    prop_oneof![
        random_one_in.saturating_sub(1).max(1) => mutated(bases, max).prop_map(|(_, t)| t),
        1 => text(),
    ]
}

/// The caps on what a refusal may quote (docs/SECURITY.md): every line at most
/// `MAX_EXCERPT` characters (and the `…` of the cut), the whole at most `max`.
pub fn check_bounded(msg: &str, max: usize) -> Result<(), TestCaseError> {
    let excerpt = fetalfarm_shared::files::MAX_EXCERPT;
    for line in msg.lines() {
        let n = line.chars().count();
        if n > excerpt + 1 {
            return Err(TestCaseError::fail(format!(
                "a line of {n} characters in the message: {}…",
                fetalfarm_shared::files::excerpt(line, 100)
            )));
        }
    }
    let n = msg.chars().count();
    if n > max + 1 {
        return Err(TestCaseError::fail(format!(
            "a message of {n} characters, over {max}"
        )));
    }
    Ok(())
}
