//! Reading a researcher's own files on their own machine (the command line, the Python
//! package), and quoting a caller's data in an error.
//!
//! A coordinator reads no file a request names (`JobSpec::resolve_shipped`): what the
//! spec names travels as content. So every path here is the local user's, and each read is
//! still capped, so that `/dev/zero` or a mistyped multi-gigabyte file is an error, not a
//! hang; an empty file is refused too, since it would send no content at all.

use std::io::Read;
use std::path::Path;

/// Reads the text of `path`, at most `cap` bytes. An unreadable, empty, oversized or
/// non-UTF-8 file is an error naming the path.
pub fn read_text(path: &Path, cap: usize) -> Result<String, String> {
    let shown = excerpt(&path.display().to_string(), MAX_PATH_SHOWN);
    let f = std::fs::File::open(path).map_err(|e| format!("cannot read {shown}: {e}"))?;
    let mut bytes = Vec::new();
    f.take(cap as u64 + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| format!("cannot read {shown}: {e}"))?;
    if bytes.len() > cap {
        return Err(format!("{shown} is larger than the cap of {cap} bytes"));
    }
    if bytes.iter().all(u8::is_ascii_whitespace) {
        return Err(format!("{shown} is empty"));
    }
    String::from_utf8(bytes).map_err(|e| format!("{shown} is not UTF-8 text: {e}"))
}

/// How much of a path an error shows, characters.
pub const MAX_PATH_SHOWN: usize = 160;

/// Longest excerpt of a caller's own data that an error quotes, characters.
pub const MAX_EXCERPT: usize = 200;

/// At most `max` characters of `s`, with `…` where it was cut.
pub fn excerpt(s: &str, max: usize) -> String {
    match s.char_indices().nth(max) {
        None => s.to_string(),
        Some((i, _)) => format!("{}…", &s[..i]),
    }
}

/// A message that leaves a coordinator: at most `max` characters, each line of it at most
/// [`MAX_EXCERPT`], so that a parser's echo of a long line of the caller's data stays a
/// short excerpt of it.
pub fn bounded_message(msg: &str, max: usize) -> String {
    let lines: Vec<String> = msg.lines().map(|l| excerpt(l, MAX_EXCERPT)).collect();
    excerpt(&lines.join("\n"), max)
}

/// Strips a UTF-8 byte-order mark, which spreadsheet programs write at the start of a CSV.
pub fn strip_bom(text: &str) -> &str {
    text.strip_prefix('\u{feff}').unwrap_or(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_excerpt_is_cut_on_a_character_boundary() {
        assert_eq!(excerpt("abc", 5), "abc");
        assert_eq!(excerpt("σσσσ", 2), "σσ…");
        let long = format!("x = \"{}\"\nnext", "y".repeat(5000));
        let b = bounded_message(&long, 1000);
        assert!(b.chars().count() <= MAX_EXCERPT + 10, "{}", b.len());
        assert!(b.ends_with("next"));
    }

    #[test]
    fn reads_are_capped_and_an_empty_file_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let empty = dir.path().join("empty.csv");
        std::fs::write(&empty, " \n").unwrap();
        let e = read_text(&empty, 100).unwrap_err();
        assert!(e.ends_with("empty.csv is empty"), "{e}");
        let big = dir.path().join("big.csv");
        std::fs::write(&big, "t".repeat(101)).unwrap();
        let e = read_text(&big, 100).unwrap_err();
        assert!(e.contains("larger than the cap of 100 bytes"), "{e}");
        assert_eq!(read_text(&big, 101).unwrap().len(), 101);
        // An endless file stops at the cap.
        let e = read_text(Path::new("/dev/zero"), 1000).unwrap_err();
        assert!(e.contains("larger than the cap"), "{e}");
        let e = read_text(&dir.path().join("missing.csv"), 100).unwrap_err();
        assert!(
            e.contains("cannot read") && e.contains("missing.csv"),
            "{e}"
        );
    }
}
