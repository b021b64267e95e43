//! The stage-2 answer parser: the model's text -> 0, 1, -1 or unparsed.
//!
//! A *label token* is the number `0`, `1` or `-1` standing alone (not part of a
//! longer number such as `10`, `0.5` or `1e3`, and not glued to a word such as
//! `x1`), or the phrase `image 1` / `image 2` (also `image1`, `Image #2`), which
//! means 0 / 1: the answer names the preferred image, and image 1 is the first
//! segment. The text is first normalised: Unicode minus and dashes become `-`,
//! letters are lower-cased, and the markdown characters `*`, `` ` ``, `#`, `~` are
//! dropped (so `**1**` reads `1`, `` `-1` `` reads `-1`).
//!
//! The rules, in order; the first that applies decides:
//!
//! 1. **exact**: the whole text, trimmed of whitespace and of the punctuation
//!    `" ' ( ) [ ] { } < > . , : ; ! ?` at both ends, is one label token:
//!    `0`, `1`, `-1`, `1.`, `"-1"`, `**1**`, `Image 2`.
//! 2. **json**: the text (a markdown code fence around it removed) is JSON: a
//!    number, a string, or an object with a key `label`, `answer`, `preference`,
//!    `choice`, `result` or `output` (any case) whose value is a number or a string
//!    that rule 1 accepts: `{"label": 1}`, `{"answer": "-1"}`. JSON that holds none
//!    of these is unparsed (no further rules).
//! 3. **marker**: a marker word (`answer`, `label`, `preference`, `choice`,
//!    `result`, `output`, `verdict`) followed by a label token, with only
//!    punctuation (`: = " ' ( [ {` and dashes of a list) and the filler words `is`,
//!    `would`, `should`, `be`, `will`, `my`, `the`, `final`, `y` in between. The
//!    last such occurrence decides: `Answer: 1`, `The answer is -1.`,
//!    `Final answer = Image 2`, `{'label': 0}` (not JSON, but marked).
//! 4. **line**: lines that are, each by itself, accepted by rule 1 all give the
//!    same value: `"0\nImage 1 shows the box on the target."`.
//! 5. **unanimous**: every label token in the text has the same value (at least
//!    one): `Image 1 better achieves the goal.`, `I choose 0 because ...`.
//!
//! Anything else is **unparsed**: prose without a label, `2`, `0.5`, or label
//! tokens that disagree without a marker or lone line (`Image 2 is better than
//! Image 1`). The teacher labels unparsed answers Skip (-1) and counts them apart
//! from answers that say -1.

use serde::{Deserialize, Serialize};

/// Which rule of the parser accepted the answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ParseRule {
    Exact,
    Json,
    Marker,
    Line,
    Unanimous,
}

/// The parser's result: `value` is 0, 1 or -1, or None when unparsed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ParsedAnswer {
    pub value: Option<i8>,
    pub rule: Option<ParseRule>,
}

impl ParsedAnswer {
    const UNPARSED: ParsedAnswer = ParsedAnswer { value: None, rule: None };

    fn by(rule: ParseRule, value: i8) -> Self {
        ParsedAnswer { value: Some(value), rule: Some(rule) }
    }
}

const MARKERS: &[&str] = &["answer", "label", "preference", "choice", "result", "output", "verdict"];
const FILLERS: &[&str] = &["is", "would", "should", "be", "will", "my", "the", "final", "y"];
const JSON_KEYS: &[&str] = &["label", "answer", "preference", "choice", "result", "output"];
const TRIM: &[char] = &['"', '\'', '(', ')', '[', ']', '{', '}', '<', '>', '.', ',', ':', ';', '!', '?'];

fn normalise(text: &str) -> String {
    text.chars()
        .filter(|c| !matches!(c, '*' | '`' | '#' | '~'))
        .map(|c| match c {
            '\u{2212}' | '\u{2010}' | '\u{2011}' | '\u{2012}' | '\u{2013}' | '\u{2014}' | '\u{FE63}' | '\u{FF0D}' => {
                '-'
            }
            c => c,
        })
        .flat_map(char::to_lowercase)
        .collect()
}

#[derive(Debug, Clone, PartialEq)]
enum Tok {
    Word(String),
    /// A number; `glued` when a letter came right before it.
    Num {
        text: String,
        glued: bool,
    },
    Punct(char),
}

fn tokenize(s: &str) -> Vec<Tok> {
    let cs: Vec<char> = s.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < cs.len() {
        let c = cs[i];
        if c.is_whitespace() {
            i += 1;
        } else if c.is_alphabetic() {
            let start = i;
            while i < cs.len() && cs[i].is_alphabetic() {
                i += 1;
            }
            out.push(Tok::Word(cs[start..i].iter().collect()));
        } else if c.is_ascii_digit()
            || (c == '-' && cs.get(i + 1).is_some_and(char::is_ascii_digit) && (i == 0 || !cs[i - 1].is_alphanumeric()))
        {
            let glued = i > 0 && cs[i - 1].is_alphabetic();
            let start = i;
            i += 1;
            while i < cs.len() && cs[i].is_ascii_digit() {
                i += 1;
            }
            // A decimal part or an exponent makes it a longer number.
            if i + 1 < cs.len() && (cs[i] == '.' || cs[i] == ',') && cs[i + 1].is_ascii_digit() {
                i += 1;
                while i < cs.len() && cs[i].is_ascii_digit() {
                    i += 1;
                }
            }
            if i < cs.len() && cs[i] == 'e' && cs.get(i + 1).is_some_and(char::is_ascii_digit) {
                i += 1;
                while i < cs.len() && cs[i].is_ascii_digit() {
                    i += 1;
                }
            }
            // Digits glued to following letters ("1st", "2d") are not labels either.
            let glued = glued || cs.get(i).is_some_and(|c| c.is_alphabetic());
            out.push(Tok::Num { text: cs[start..i].iter().collect(), glued });
        } else {
            out.push(Tok::Punct(c));
            i += 1;
        }
    }
    out
}

fn num_label(text: &str) -> Option<i8> {
    match text {
        "0" | "-0" => Some(0),
        "1" => Some(1),
        "-1" => Some(-1),
        _ => None,
    }
}

/// A label token starting at `toks[i]`: (value, tokens consumed).
fn label_at(toks: &[Tok], i: usize) -> Option<(i8, usize)> {
    match toks.get(i)? {
        Tok::Num { text, glued: false } => num_label(text).map(|v| (v, 1)),
        Tok::Word(w) if w == "image" || w == "img" => {
            let mut j = i + 1;
            if matches!(toks.get(j), Some(Tok::Punct('#'))) {
                j += 1;
            }
            match toks.get(j)? {
                Tok::Num { text, .. } if text == "1" => Some((0, j - i + 1)),
                Tok::Num { text, .. } if text == "2" => Some((1, j - i + 1)),
                _ => None,
            }
        }
        _ => None,
    }
}

fn exact(s: &str) -> Option<i8> {
    let t = s.trim_matches(|c: char| c.is_whitespace() || TRIM.contains(&c));
    if t.is_empty() {
        return None;
    }
    let toks = tokenize(t);
    match label_at(&toks, 0) {
        Some((v, n)) if n == toks.len() => Some(v),
        _ => None,
    }
}

fn strip_fence(s: &str) -> &str {
    let t = s.trim();
    if let Some(rest) = t.strip_prefix("```") {
        let rest = rest.split_once('\n').map_or("", |(_, body)| body);
        rest.trim_end().strip_suffix("```").unwrap_or(rest).trim()
    } else {
        t
    }
}

fn json_value(v: &serde_json::Value) -> Option<i8> {
    match v {
        serde_json::Value::Number(n) => n.as_i64().and_then(|i| num_label(&i.to_string())),
        serde_json::Value::String(s) => exact(&normalise(s)),
        _ => None,
    }
}

fn json_rule(raw: &str) -> Option<Option<i8>> {
    let body = strip_fence(raw);
    let v: serde_json::Value = serde_json::from_str(body).ok()?;
    Some(match &v {
        serde_json::Value::Object(map) => {
            map.iter().find(|(k, _)| JSON_KEYS.contains(&k.to_lowercase().as_str())).and_then(|(_, v)| json_value(v))
        }
        other => json_value(other),
    })
}

fn marker_rule(toks: &[Tok]) -> Option<i8> {
    let mut found = None;
    for (i, t) in toks.iter().enumerate() {
        let Tok::Word(w) = t else { continue };
        if !MARKERS.contains(&w.as_str()) {
            continue;
        }
        let mut j = i + 1;
        while let Some(t) = toks.get(j) {
            match t {
                Tok::Punct(':' | '=' | '"' | '\'' | '(' | '[' | '{' | '-' | '>') => j += 1,
                Tok::Word(w) if FILLERS.contains(&w.as_str()) => j += 1,
                _ => break,
            }
        }
        if let Some((v, _)) = label_at(toks, j) {
            found = Some(v);
        }
    }
    found
}

fn agree(values: impl IntoIterator<Item = i8>) -> Option<i8> {
    let mut it = values.into_iter();
    let first = it.next()?;
    it.all(|v| v == first).then_some(first)
}

fn unanimous_rule(toks: &[Tok]) -> Option<i8> {
    let mut values = Vec::new();
    let mut i = 0;
    while i < toks.len() {
        if let Some((v, n)) = label_at(toks, i) {
            values.push(v);
            i += n;
        } else {
            i += 1;
        }
    }
    agree(values)
}

/// Parse a stage-2 answer (see the module docs for the rules).
pub fn parse_answer(text: &str) -> ParsedAnswer {
    let norm = normalise(text);
    if let Some(v) = exact(&norm) {
        return ParsedAnswer::by(ParseRule::Exact, v);
    }
    // JSON is judged on the raw text (markdown stripping would break strings).
    if let Some(result) = json_rule(text) {
        return match result {
            Some(v) => ParsedAnswer::by(ParseRule::Json, v),
            None => ParsedAnswer::UNPARSED,
        };
    }
    let toks = tokenize(&norm);
    if let Some(v) = marker_rule(&toks) {
        return ParsedAnswer::by(ParseRule::Marker, v);
    }
    if let Some(v) = agree(norm.lines().filter_map(exact)) {
        return ParsedAnswer::by(ParseRule::Line, v);
    }
    if let Some(v) = unanimous_rule(&toks) {
        return ParsedAnswer::by(ParseRule::Unanimous, v);
    }
    ParsedAnswer::UNPARSED
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(s: &str) -> Option<i8> {
        parse_answer(s).value
    }

    fn rule(s: &str) -> Option<ParseRule> {
        parse_answer(s).rule
    }

    #[test]
    fn exact_forms() {
        for (s, v) in [
            ("0", 0),
            ("1", 1),
            ("-1", -1),
            (" 1\n", 1),
            ("1.", 1),
            ("**1**", 1),
            ("`-1`", -1),
            ("\"0\"", 0),
            ("(1)", 1),
            ("\u{2212}1", -1),
            ("\u{2013}1", -1),
            ("Image 1", 0),
            ("image 2.", 1),
            ("Image1", 0),
            ("**Image #2**", 1),
        ] {
            assert_eq!(p(s), Some(v), "{s:?}");
            assert_eq!(rule(s), Some(ParseRule::Exact), "{s:?}");
        }
    }

    #[test]
    fn json_forms() {
        for (s, v) in [
            ("{\"label\": 1}", 1),
            ("{\"Label\": -1}", -1),
            ("{\"answer\": \"0\"}", 0),
            ("{\"preference\": \"Image 2\"}", 1),
            ("```json\n{\"label\": 0}\n```", 0),
            ("{\"reasoning\": \"image 2 has it\", \"label\": 1}", 1),
        ] {
            assert_eq!(p(s), Some(v), "{s:?}");
            assert_eq!(rule(s), Some(ParseRule::Json), "{s:?}");
        }
        assert_eq!(p("{\"label\": 2}"), None);
        assert_eq!(p("{\"reason\": \"no idea\"}"), None);
        assert_eq!(p("[1, 0]"), None);
    }

    #[test]
    fn marker_forms() {
        for (s, v) in [
            ("Answer: 1", 1),
            ("The answer is -1.", -1),
            ("Label = 0", 0),
            ("Final answer: **Image 2**", 1),
            ("{'label': 1}", 1),
            ("{label: -1}", -1),
            ("Image 1 shows less progress than Image 2. My answer would be 1", 1),
            ("answer: 0\nfinal answer: 1", 1),
            ("preference -> image 1", 0),
        ] {
            assert_eq!(p(s), Some(v), "{s:?}");
            assert_eq!(rule(s), Some(ParseRule::Marker), "{s:?}");
        }
    }

    #[test]
    fn line_and_unanimous_forms() {
        assert_eq!(p("1\nImage 2 shows the box over the blue area, image 1 does not."), Some(1));
        assert_eq!(rule("1\nImage 2 shows the box over the blue area, image 1 does not."), Some(ParseRule::Line));
        assert_eq!(p("Image 2 better achieves the goal."), Some(1));
        assert_eq!(rule("Image 2 better achieves the goal."), Some(ParseRule::Unanimous));
        assert_eq!(p("I would say 0, since image 1 is closer."), Some(0));
        assert_eq!(p("There is no difference: -1"), Some(-1));
    }

    #[test]
    fn unparsed_forms() {
        for s in [
            "",
            "   ",
            "I cannot tell which image is better.",
            "2",
            "0.5",
            "10",
            "1e3",
            "Image 3",
            "Image 2 is better than Image 1",
            "0\n1",
            "x1 and y0",
            "the 1st image",
            "-",
            "{\"label\": null}",
        ] {
            assert_eq!(parse_answer(s), ParsedAnswer::UNPARSED, "{s:?}");
        }
    }
}
