//! Prompt templates of the two-stage query, loaded from a TOML file.
//!
//! The file (default `pipelines/prompts/rl_vlm_f.toml`):
//!
//! ```toml
//! format = 1                      # required, must be 1
//! system = ""                     # optional system message of both stages ("" = none)
//!
//! [stage1]                        # one user message: text, image 1, text, image 2, text
//! before_first_image = "Consider the following two images:\nImage 1:"
//! before_second_image = "Image 2:"
//! question = "The task goal is: \"{task}\".{hint}\nWhich image better achieves it?"
//!
//! [stage2]                        # one text-only user message
//! text = "...{stage1_prompt}\n{stage1_answer}\n... Reply 0, 1 or -1 ..."
//!
//! [hint]                          # what {hint} expands to when a hint is given
//! text = "\nPrivileged simulator facts: {facts}"
//! ```
//!
//! Placeholders are `{name}`; `{{` and `}}` are literal braces. Substituted values
//! are never re-scanned. Allowed placeholders per key:
//!
//! | key | placeholders |
//! |---|---|
//! | `system` | none |
//! | `stage1.before_first_image`, `stage1.before_second_image`, `stage1.question` | `{task}`, `{hint}` |
//! | `stage2.text` | `{task}`, `{hint}`, `{stage1_prompt}`, `{stage1_answer}` (required) |
//! | `hint.text` | `{facts}` (required) |
//!
//! `{task}` must appear in a stage-1 text. `{hint}` expands to `hint.text` with
//! `{facts}` = the caller's hint string when `privileged_hint` is on and the query
//! has a hint, else to nothing. `{stage1_prompt}` is the rendered `stage1.question`
//! and `{stage1_answer}` the model's stage-1 reply (RL-VLM-F's summary prompt puts
//! both at the beginning of stage 2). Text parts that render empty are not sent.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::config::VlmConfigError;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Var {
    Task,
    Hint,
    Stage1Prompt,
    Stage1Answer,
    Facts,
}

impl Var {
    fn name(self) -> &'static str {
        match self {
            Var::Task => "task",
            Var::Hint => "hint",
            Var::Stage1Prompt => "stage1_prompt",
            Var::Stage1Answer => "stage1_answer",
            Var::Facts => "facts",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
enum Segment {
    Lit(String),
    Var(Var),
}

/// One parsed template string.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Template {
    source: String,
    segments: Vec<Segment>,
}

impl Template {
    fn parse(source: &str, key: &str, allowed: &[Var]) -> Result<Template, String> {
        let allowed_list = || {
            if allowed.is_empty() {
                "none".to_string()
            } else {
                allowed.iter().map(|v| format!("{{{}}}", v.name())).collect::<Vec<_>>().join(", ")
            }
        };
        let mut segments = Vec::new();
        let mut lit = String::new();
        let mut chars = source.char_indices().peekable();
        while let Some((i, c)) = chars.next() {
            match c {
                '{' if chars.peek().map(|p| p.1) == Some('{') => {
                    chars.next();
                    lit.push('{');
                }
                '}' if chars.peek().map(|p| p.1) == Some('}') => {
                    chars.next();
                    lit.push('}');
                }
                '{' => {
                    let rest = &source[i + 1..];
                    let Some(end) = rest.find('}') else {
                        return Err(format!(
                            "key `{key}`: unclosed `{{` at byte {i} (write `{{{{` for a literal brace)"
                        ));
                    };
                    let name = &rest[..end];
                    let var = allowed.iter().copied().find(|v| v.name() == name).ok_or_else(|| {
                        format!(
                            "key `{key}`: unknown placeholder `{{{name}}}`; allowed here: {} (write `{{{{` for a literal brace)",
                            allowed_list()
                        )
                    })?;
                    // Skip the name and the closing brace.
                    for _ in 0..name.chars().count() + 1 {
                        chars.next();
                    }
                    if !lit.is_empty() {
                        segments.push(Segment::Lit(std::mem::take(&mut lit)));
                    }
                    segments.push(Segment::Var(var));
                }
                '}' => return Err(format!("key `{key}`: stray `}}` at byte {i} (write `}}}}` for a literal brace)")),
                c => lit.push(c),
            }
        }
        if !lit.is_empty() {
            segments.push(Segment::Lit(lit));
        }
        Ok(Template { source: source.to_string(), segments })
    }

    fn uses(&self, var: Var) -> bool {
        self.segments.contains(&Segment::Var(var))
    }

    fn render(&self, value: &dyn Fn(Var) -> String) -> String {
        let mut out = String::new();
        for s in &self.segments {
            match s {
                Segment::Lit(l) => out.push_str(l),
                Segment::Var(v) => out.push_str(&value(*v)),
            }
        }
        out
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    format: u32,
    #[serde(default)]
    system: String,
    stage1: RawStage1,
    stage2: RawStage2,
    hint: RawHint,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStage1 {
    #[serde(default)]
    before_first_image: String,
    #[serde(default)]
    before_second_image: String,
    question: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStage2 {
    text: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawHint {
    text: String,
}

/// The validated templates of one prompt file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PromptTemplates {
    file: PathBuf,
    system: Template,
    before_first_image: Template,
    before_second_image: Template,
    question: Template,
    stage2: Template,
    hint: Template,
}

/// The prompts of one query, rendered; the stage-2 text waits for the stage-1 answer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RenderedPrompts {
    /// System message of both stages ("" = none).
    pub system: String,
    /// Stage-1 text before the first image.
    pub before_first_image: String,
    /// Stage-1 text between the images.
    pub before_second_image: String,
    /// Stage-1 text after both images (the question; `{stage1_prompt}`).
    pub question: String,
    /// Stage-2 text split at each `{stage1_answer}`.
    stage2_parts: Vec<String>,
}

impl RenderedPrompts {
    /// The stage-2 text for `stage1_answer`.
    pub fn stage2(&self, stage1_answer: &str) -> String {
        self.stage2_parts.join(stage1_answer)
    }

    /// The stage-2 text with `{stage1_answer}` left in place (cache key, logs).
    pub fn stage2_template(&self) -> String {
        self.stage2_parts.join("{stage1_answer}")
    }
}

impl PromptTemplates {
    /// Read and validate a prompt file.
    pub fn load(path: &Path) -> Result<Self, VlmConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| VlmConfigError::Prompt { file: path.to_path_buf(), message: format!("cannot read: {e}") })?;
        Self::parse(&text, path)
    }

    /// Validate the text of a prompt file (`file` names it in errors).
    pub fn parse(text: &str, file: &Path) -> Result<Self, VlmConfigError> {
        let err = |message: String| VlmConfigError::Prompt { file: file.to_path_buf(), message };
        let raw: RawFile = toml::from_str(text).map_err(|e| err(e.to_string()))?;
        if raw.format != 1 {
            return Err(err(format!("key `format` = {} is not supported; allowed: 1", raw.format)));
        }
        use Var::*;
        let t = |src: &str, key: &str, allowed: &[Var]| Template::parse(src, key, allowed).map_err(err);
        let p = PromptTemplates {
            file: file.to_path_buf(),
            system: t(&raw.system, "system", &[])?,
            before_first_image: t(&raw.stage1.before_first_image, "stage1.before_first_image", &[Task, Hint])?,
            before_second_image: t(&raw.stage1.before_second_image, "stage1.before_second_image", &[Task, Hint])?,
            question: t(&raw.stage1.question, "stage1.question", &[Task, Hint])?,
            stage2: t(&raw.stage2.text, "stage2.text", &[Task, Hint, Stage1Prompt, Stage1Answer])?,
            hint: t(&raw.hint.text, "hint.text", &[Facts])?,
        };
        if ![&p.before_first_image, &p.before_second_image, &p.question].iter().any(|t| t.uses(Task)) {
            return Err(err("no stage-1 text (`stage1.*`) contains `{task}`".into()));
        }
        if !p.stage2.uses(Stage1Answer) {
            return Err(err("key `stage2.text` must contain `{stage1_answer}` (the model's stage-1 reply)".into()));
        }
        if !p.hint.uses(Facts) {
            return Err(err("key `hint.text` must contain `{facts}` (the caller's hint)".into()));
        }
        Ok(p)
    }

    /// The file the templates came from.
    pub fn file(&self) -> &Path {
        &self.file
    }

    /// Whether any prompt text contains `{hint}` (needed when `privileged_hint` is on).
    pub fn uses_hint(&self) -> bool {
        [&self.before_first_image, &self.before_second_image, &self.question, &self.stage2]
            .iter()
            .any(|t| t.uses(Var::Hint))
    }

    /// Render one query's prompts; `facts` = the query's hint (None: `{hint}` is empty).
    pub fn render(&self, task: &str, facts: Option<&str>) -> RenderedPrompts {
        let hint = match facts {
            Some(f) => self.hint.render(&|_| f.to_string()),
            None => String::new(),
        };
        let base = |v: Var| match v {
            Var::Task => task.to_string(),
            Var::Hint => hint.clone(),
            _ => String::new(),
        };
        let question = self.question.render(&base);
        // Split the stage-2 template at {stage1_answer}, rendering the rest.
        let mut stage2_parts = vec![String::new()];
        for s in &self.stage2.segments {
            match s {
                Segment::Lit(l) => stage2_parts.last_mut().unwrap().push_str(l),
                Segment::Var(Var::Stage1Answer) => stage2_parts.push(String::new()),
                Segment::Var(Var::Stage1Prompt) => stage2_parts.last_mut().unwrap().push_str(&question),
                Segment::Var(v) => stage2_parts.last_mut().unwrap().push_str(&base(*v)),
            }
        }
        RenderedPrompts {
            system: self.system.render(&base),
            before_first_image: self.before_first_image.render(&base),
            before_second_image: self.before_second_image.render(&base),
            question,
            stage2_parts,
        }
    }

    /// The templates' source texts, in a fixed order (for diagnostics).
    pub fn sources(&self) -> [(&'static str, &str); 6] {
        [
            ("system", &self.system.source),
            ("stage1.before_first_image", &self.before_first_image.source),
            ("stage1.before_second_image", &self.before_second_image.source),
            ("stage1.question", &self.question.source),
            ("stage2.text", &self.stage2.source),
            ("hint.text", &self.hint.source),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn default_file() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../pipelines/prompts/rl_vlm_f.toml")
    }

    const MIN: &str = r#"
format = 1
[stage1]
question = "Goal: {task}{hint} {{literal}}"
[stage2]
text = "Q: {stage1_prompt}\nA: {stage1_answer}\nLabel? ({task})"
[hint]
text = " [facts: {facts}]"
"#;

    #[test]
    fn shipped_default_file_is_valid() {
        let p = PromptTemplates::load(&default_file()).unwrap();
        assert!(p.uses_hint());
        let r = p.render("push red box down towards blue rectangle area", None);
        assert!(r.question.contains("push red box down towards blue rectangle area"));
        assert!(!r.question.contains('{'), "{}", r.question);
        let s2 = r.stage2("Image 2 is better.");
        assert!(s2.contains("Image 2 is better."));
        assert!(s2.contains(&r.question));
        assert!(s2.contains("-1"));
    }

    #[test]
    fn render_substitutes_once_and_keeps_literal_braces() {
        let p = PromptTemplates::parse(MIN, Path::new("m.toml")).unwrap();
        let r = p.render("lift {hint}", Some("box at z=0.1"));
        assert_eq!(r.question, "Goal: lift {hint} [facts: box at z=0.1] {literal}");
        assert_eq!(
            r.stage2("{stage1_answer} x"),
            format!("Q: {}\nA: {{stage1_answer}} x\nLabel? (lift {{hint}})", r.question)
        );
        assert_eq!(r.stage2_template(), format!("Q: {}\nA: {{stage1_answer}}\nLabel? (lift {{hint}})", r.question));
        let r = p.render("lift", None);
        assert_eq!(r.question, "Goal: lift {literal}");
        assert_eq!(r.before_first_image, "");
    }

    #[test]
    fn errors_name_the_key() {
        let bad = MIN.replace("{stage1_prompt}", "{stage1_promt}");
        let e = PromptTemplates::parse(&bad, Path::new("m.toml")).unwrap_err().to_string();
        assert!(e.contains("stage2.text") && e.contains("{stage1_promt}") && e.contains("m.toml"), "{e}");
        let bad = MIN.replace("A: {stage1_answer}", "A:");
        let e = PromptTemplates::parse(&bad, Path::new("m.toml")).unwrap_err().to_string();
        assert!(e.contains("stage2.text") && e.contains("{stage1_answer}"), "{e}");
        let bad = MIN.replace("Goal: {task}", "Goal:");
        let e = PromptTemplates::parse(&bad, Path::new("m.toml")).unwrap_err().to_string();
        assert!(e.contains("{task}"), "{e}");
        let bad = MIN.replace("format = 1", "format = 1\nsytem = \"x\"");
        let e = PromptTemplates::parse(&bad, Path::new("m.toml")).unwrap_err().to_string();
        assert!(e.contains("sytem"), "{e}");
        let bad = MIN.replace("{{literal}}", "{literal");
        let e = PromptTemplates::parse(&bad, Path::new("m.toml")).unwrap_err().to_string();
        assert!(e.contains("stage1.question"), "{e}");
        let bad = MIN.replace("format = 1", "format = 2");
        let e = PromptTemplates::parse(&bad, Path::new("m.toml")).unwrap_err().to_string();
        assert!(e.contains("format"), "{e}");
        let bad = MIN.replace("{facts}", "{task}");
        let e = PromptTemplates::parse(&bad, Path::new("m.toml")).unwrap_err().to_string();
        assert!(e.contains("hint.text"), "{e}");
        let e = PromptTemplates::load(Path::new("/nonexistent/p.toml")).unwrap_err();
        assert_eq!(e.key(), "prompt_file");
    }
}
