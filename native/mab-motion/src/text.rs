//! The small text helpers the ASF, AMC and BVH readers share: line splitting that accepts
//! CRLF, LF and lone CR; numbers that must be finite; errors that quote at most a short piece
//! of bad input.

use std::path::Path;

use crate::{Error, Result};

/// The whole file as text. Bytes that are not UTF-8 are a parse error naming the line.
pub(crate) fn read_text(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    String::from_utf8(bytes).map_err(|e| {
        let at = e.utf8_error().valid_up_to();
        let bytes = e.as_bytes();
        let line = 1 + bytes[..at].iter().filter(|b| **b == b'\n').count();
        Error::parse(
            path,
            line,
            format!("not a text file: invalid UTF-8 at byte offset {at}"),
        )
    })
}

/// Lines numbered from 1, with `\r\n`, `\n` or a lone `\r` as the terminator.
pub(crate) fn numbered_lines(text: &str) -> NumberedLines<'_> {
    NumberedLines {
        rest: text,
        line: 0,
    }
}

pub(crate) struct NumberedLines<'a> {
    rest: &'a str,
    line: usize,
}

impl<'a> Iterator for NumberedLines<'a> {
    type Item = (usize, &'a str);

    fn next(&mut self) -> Option<Self::Item> {
        if self.rest.is_empty() {
            return None;
        }
        self.line += 1;
        let (line, rest) = match self.rest.find(['\r', '\n']) {
            Some(i) => {
                let skip = if self.rest[i..].starts_with("\r\n") {
                    2
                } else {
                    1
                };
                (&self.rest[..i], &self.rest[i + skip..])
            }
            None => (self.rest, ""),
        };
        self.rest = rest;
        Some((self.line, line))
    }
}

/// The line an "unexpected end of file" error names: the last line there is (1 for an empty
/// text).
pub(crate) fn last_line_number(text: &str) -> usize {
    numbered_lines(text).count().max(1)
}

/// A piece of input quoted in an error message, cut short so garbage cannot flood it.
pub(crate) fn quote(s: &str) -> String {
    const MAX: usize = 40;
    if s.chars().count() <= MAX {
        format!("{s:?}")
    } else {
        let head: String = s.chars().take(MAX).collect();
        format!("{head:?}...")
    }
}

/// Parses one finite number; `what` says what was expected there.
pub(crate) fn number(tok: &str, file: &Path, line: usize, what: &str) -> Result<f64> {
    match tok.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        Ok(_) => Err(Error::parse(
            file,
            line,
            format!("expected {what} (a finite number), found {}", quote(tok)),
        )),
        Err(_) => Err(Error::parse(
            file,
            line,
            format!("expected {what} (a number), found {}", quote(tok)),
        )),
    }
}

/// Parses `N` numbers from `toks`, which must hold exactly `N`.
pub(crate) fn numbers<const N: usize>(
    toks: &[&str],
    file: &Path,
    line: usize,
    what: &str,
) -> Result<[f64; N]> {
    if toks.len() != N {
        return Err(Error::parse(
            file,
            line,
            format!("expected {N} numbers for {what}, found {}", toks.len()),
        ));
    }
    let mut out = [0.0; N];
    for (o, t) in out.iter_mut().zip(toks) {
        *o = number(t, file, line, what)?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_endings_of_every_kind() {
        let lines: Vec<_> = numbered_lines("a\r\nb\nc\rd\n\ne").collect();
        assert_eq!(
            lines,
            vec![(1, "a"), (2, "b"), (3, "c"), (4, "d"), (5, ""), (6, "e")]
        );
        assert_eq!(numbered_lines("").count(), 0);
        assert_eq!(numbered_lines("x\n").count(), 1);
        assert_eq!(last_line_number(""), 1);
        assert_eq!(last_line_number("a\nb\n"), 2);
    }

    #[test]
    fn numbers_must_be_finite() {
        let f = Path::new("f");
        assert_eq!(number("-1.5e-3", f, 1, "x").ok(), Some(-1.5e-3));
        assert!(number("nan", f, 1, "x").is_err());
        assert!(number("inf", f, 1, "x").is_err());
        assert!(number("1.2.3", f, 1, "x").is_err());
        assert!(numbers::<3>(&["1", "2"], f, 1, "x").is_err());
    }
}
