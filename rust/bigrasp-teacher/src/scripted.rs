//! BPref's scripted teacher (Lee et al. 2021, "B-Pref"; FACTS section 6): labels from
//! the ground-truth rewards, with the benchmark's five kinds of human-like noise.
//!
//! For a query with per-step rewards r^1, r^2 (length L) and undiscounted returns
//! R1 = sum_t r^1_t, R2 = sum_t r^2_t, [`ScriptedTeacher`] answers, in BPref's order:
//!
//! 1. **skip** (`eps_skip`): with `thres_skip = eps_skip * margin`, if
//!    `thres_skip > 0` and `max(R1, R2) <= thres_skip` the query is skipped
//!    ([`Label::Skip`]). BPref keeps a query only when `max(R1, R2) > thres_skip`, so a
//!    maximum exactly at the threshold is skipped; with a zero or negative threshold
//!    nothing is skipped.
//! 2. **myopic** (`gamma`): the teacher compares the discounted returns
//!    `D = sum_t gamma^(L-1-t) r_t` ([`myopic_weights`]): the last step weighs 1, earlier
//!    ones less. gamma = 1 gives D = R.
//! 3. **rationality** (`beta`): finite beta draws the label from Bradley-Terry,
//!    `P(Second) = softmax(beta [D1, D2])[1] = sigmoid(beta (D2 - D1))`;
//!    beta = inf is perfectly rational: Second if `D1 < D2`, else First (ties go to
//!    First, as BPref's `1 * (D1 < D2)`). BPref spells "rational" as beta <= 0;
//!    here it is `inf` and beta <= 0 is rejected.
//! 4. **mistake** (`eps_mistake`): with probability eps_mistake the First/Second
//!    label is flipped (`u < eps_mistake` for u uniform on [0, 1); BPref's `<=` would
//!    flip with probability 2^-53 even at eps 0).
//! 5. **equal** (`eps_equal`): with `thres_equal = eps_equal * margin`, if
//!    `|R1 - R2| < thres_equal` the label is [`Label::Equal`], whatever 3 and 4 gave
//!    (strict: a difference exactly at the threshold is not equal).
//!
//! Skip and equal compare the undiscounted returns R, not D. `margin` is the return
//! scale set with [`ScriptedTeacher::set_margin`], in BPref the mean return of the
//! last 10 training episodes times segment length / episode length ([`bpref_margin`]).
//! Upstream multiplies eps in twice after the first session (eps^2 x margin); here the
//! thresholds are always eps x margin.
//!
//! Randomness: every query takes exactly two uniforms from the teacher's stream (the
//! Bradley-Terry draw, then the mistake draw), skipped or not and whatever the noise
//! parameters, so a given seed and query position give the same draws under every
//! preset. A batch that fails validation draws nothing.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::rng::Xoshiro256PlusPlus;
use crate::{Label, LabelFuture, LabelRecord, Query, Teacher, TeacherError};

/// A config value the scripted teacher cannot use. Keys are those of
/// [`ScriptedTeacherConfig`]; a caller embedding it under a table prefixes them.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TeacherConfigError {
    #[error("key `{key}` = {value} is out of range; allowed: {allowed}")]
    Range { key: &'static str, value: String, allowed: &'static str },
    #[error("key `preset` = \"{name}\" is not a preset; allowed: {}", Preset::NAMES.join(", "))]
    UnknownPreset { name: String },
}

impl TeacherConfigError {
    /// The offending key (`beta`, `gamma`, `eps_mistake`, `eps_skip`, `eps_equal`, `preset`).
    pub fn key(&self) -> &'static str {
        match self {
            TeacherConfigError::Range { key, .. } => key,
            TeacherConfigError::UnknownPreset { .. } => "preset",
        }
    }
}

/// The five BPref noise parameters, resolved.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseModel {
    /// Rationality: Bradley-Terry temperature, > 0; `f64::INFINITY` = perfectly rational.
    pub beta: f64,
    /// Myopic discount in (0, 1]; 1 = not myopic.
    pub gamma: f64,
    /// Probability of flipping a preference, in [0, 1].
    pub eps_mistake: f64,
    /// Skip threshold as a fraction of the margin, in [0, 1].
    pub eps_skip: f64,
    /// Equal threshold as a fraction of the margin, in [0, 1].
    pub eps_equal: f64,
}

impl NoiseModel {
    /// BPref's oracle: beta = inf (upstream -1), gamma 1, no mistakes, skips or equals.
    pub const ORACLE: NoiseModel =
        NoiseModel { beta: f64::INFINITY, gamma: 1.0, eps_mistake: 0.0, eps_skip: 0.0, eps_equal: 0.0 };

    /// Check every parameter; the error names the first bad key and its range.
    pub fn validate(&self) -> Result<(), TeacherConfigError> {
        fn check(key: &'static str, v: f64, ok: bool, allowed: &'static str) -> Result<(), TeacherConfigError> {
            if ok {
                Ok(())
            } else {
                Err(TeacherConfigError::Range { key, value: format!("{v}"), allowed })
            }
        }
        let unit = |v: f64| (0.0..=1.0).contains(&v);
        check(
            "beta",
            self.beta,
            self.beta > 0.0,
            "greater than 0, or inf for the perfectly rational teacher (BPref's beta <= 0)",
        )?;
        check("gamma", self.gamma, self.gamma > 0.0 && self.gamma <= 1.0, "greater than 0, at most 1")?;
        check("eps_mistake", self.eps_mistake, unit(self.eps_mistake), "0 to 1")?;
        check("eps_skip", self.eps_skip, unit(self.eps_skip), "0 to 1 (a fraction of the margin)")?;
        check("eps_equal", self.eps_equal, unit(self.eps_equal), "0 to 1 (a fraction of the margin)")?;
        Ok(())
    }
}

/// BPref's named teachers (FACTS section 6): each changes one parameter of the oracle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Perfectly rational, no noise.
    #[default]
    Oracle,
    /// eps_mistake = 0.1.
    Mistake,
    /// beta = 1 (Bradley-Terry sampling).
    Noisy,
    /// eps_skip = 0.1.
    Skip,
    /// gamma = 0.9.
    Myopic,
    /// eps_equal = 0.1.
    Equal,
}

impl Preset {
    pub const ALL: [Preset; 6] =
        [Preset::Oracle, Preset::Mistake, Preset::Noisy, Preset::Skip, Preset::Myopic, Preset::Equal];
    pub const NAMES: [&'static str; 6] = ["oracle", "mistake", "noisy", "skip", "myopic", "equal"];

    pub fn name(self) -> &'static str {
        Self::NAMES[self as usize]
    }

    /// The preset's parameters (BPref's values).
    pub fn noise_model(self) -> NoiseModel {
        let o = NoiseModel::ORACLE;
        match self {
            Preset::Oracle => o,
            Preset::Mistake => NoiseModel { eps_mistake: 0.1, ..o },
            Preset::Noisy => NoiseModel { beta: 1.0, ..o },
            Preset::Skip => NoiseModel { eps_skip: 0.1, ..o },
            Preset::Myopic => NoiseModel { gamma: 0.9, ..o },
            Preset::Equal => NoiseModel { eps_equal: 0.1, ..o },
        }
    }
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Preset {
    type Err = TeacherConfigError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Preset::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| TeacherConfigError::UnknownPreset { name: s.to_string() })
    }
}

/// The scripted teacher's config: a preset, optional overrides of its parameters, a seed.
///
/// Default: preset `oracle`, no overrides, seed 0, i.e. beta = inf, gamma = 1 and
/// every eps 0. In TOML, `beta = inf` selects the rational teacher explicitly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct ScriptedTeacherConfig {
    /// oracle, mistake, noisy, skip, myopic or equal.
    pub preset: Preset,
    /// Override of the Bradley-Terry temperature (> 0, inf = rational).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub beta: Option<f64>,
    /// Override of the myopic discount (0, 1].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gamma: Option<f64>,
    /// Override of the mistake probability [0, 1].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub eps_mistake: Option<f64>,
    /// Override of the skip fraction [0, 1].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub eps_skip: Option<f64>,
    /// Override of the equal fraction [0, 1].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub eps_equal: Option<f64>,
    /// Seed of the teacher's random stream.
    pub seed: u64,
}

impl ScriptedTeacherConfig {
    /// A preset without overrides.
    pub fn preset(preset: Preset, seed: u64) -> Self {
        Self { preset, seed, ..Self::default() }
    }

    /// The preset's parameters with the overrides applied, validated.
    pub fn noise_model(&self) -> Result<NoiseModel, TeacherConfigError> {
        let p = self.preset.noise_model();
        let m = NoiseModel {
            beta: self.beta.unwrap_or(p.beta),
            gamma: self.gamma.unwrap_or(p.gamma),
            eps_mistake: self.eps_mistake.unwrap_or(p.eps_mistake),
            eps_skip: self.eps_skip.unwrap_or(p.eps_skip),
            eps_equal: self.eps_equal.unwrap_or(p.eps_equal),
        };
        m.validate()?;
        Ok(m)
    }

    /// Every override in range (the presets themselves are).
    pub fn validate(&self) -> Result<(), TeacherConfigError> {
        self.noise_model().map(|_| ())
    }

    /// `scripted:<preset>`, then `+key=value,...` for the overrides that change the preset.
    pub fn teacher_name(&self) -> String {
        let p = self.preset.noise_model();
        let overrides = [
            ("beta", self.beta, p.beta),
            ("gamma", self.gamma, p.gamma),
            ("eps_mistake", self.eps_mistake, p.eps_mistake),
            ("eps_skip", self.eps_skip, p.eps_skip),
            ("eps_equal", self.eps_equal, p.eps_equal),
        ];
        let changed: Vec<String> = overrides
            .iter()
            .filter_map(|&(k, v, preset)| v.filter(|v| *v != preset).map(|v| format!("{k}={v}")))
            .collect();
        let mut name = format!("scripted:{}", self.preset);
        if !changed.is_empty() {
            name.push('+');
            name.push_str(&changed.join(","));
        }
        name
    }
}

/// BPref's weights of a myopic teacher over a segment of `len` steps:
/// `w_t = gamma^(len-1-t)`, so the last step weighs 1.
pub fn myopic_weights(gamma: f64, len: usize) -> Vec<f64> {
    (0..len).map(|t| gamma.powi((len - 1 - t) as i32)).collect()
}

/// `sum_t gamma^(L-1-t) r_t` (Horner's scheme; with gamma = 1 bit-identical to the
/// plain f64 sum of [`Query::first_return`]).
pub fn discounted_return(rewards: &[f32], gamma: f64) -> f64 {
    rewards.iter().fold(0.0, |acc, &r| acc * gamma + f64::from(r))
}

/// BPref's margin: the mean of recent training episodes' true returns (upstream: the
/// last 10) scaled to a segment, `mean * segment_len / episode_len`. None without
/// returns or with a zero episode length.
pub fn bpref_margin(recent_episode_returns: &[f64], segment_len: usize, episode_len: usize) -> Option<f64> {
    if recent_episode_returns.is_empty() || episode_len == 0 {
        return None;
    }
    let mean = recent_episode_returns.iter().sum::<f64>() / recent_episode_returns.len() as f64;
    Some(mean * segment_len as f64 / episode_len as f64)
}

fn sigmoid(x: f64) -> f64 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// BPref's scripted teacher; see the module docs for the exact noise model.
#[derive(Debug, Clone)]
pub struct ScriptedTeacher {
    name: String,
    noise: NoiseModel,
    margin: Option<f64>,
    rng: Xoshiro256PlusPlus,
}

impl ScriptedTeacher {
    pub fn new(config: &ScriptedTeacherConfig) -> Result<Self, TeacherConfigError> {
        Ok(Self {
            name: config.teacher_name(),
            noise: config.noise_model()?,
            margin: None,
            rng: Xoshiro256PlusPlus::seed_from_u64(config.seed),
        })
    }

    /// A preset without overrides (presets are always valid).
    pub fn from_preset(preset: Preset, seed: u64) -> Self {
        Self::new(&ScriptedTeacherConfig::preset(preset, seed)).expect("presets are valid")
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn noise_model(&self) -> &NoiseModel {
        &self.noise
    }

    pub fn margin(&self) -> Option<f64> {
        self.margin
    }

    /// Set the return scale of the skip and equal thresholds ([`bpref_margin`]).
    /// Any finite value; a zero or negative margin turns skip and equal off, as upstream.
    pub fn set_margin(&mut self, margin: f64) -> Result<(), TeacherError> {
        if !margin.is_finite() {
            return Err(TeacherError::InvalidMargin { value: margin });
        }
        self.margin = Some(margin);
        Ok(())
    }

    /// `eps_skip * margin` (0 before a margin is set).
    pub fn skip_threshold(&self) -> f64 {
        self.noise.eps_skip * self.margin.unwrap_or(0.0)
    }

    /// `eps_equal * margin` (0 before a margin is set).
    pub fn equal_threshold(&self) -> f64 {
        self.noise.eps_equal * self.margin.unwrap_or(0.0)
    }

    /// Label a batch synchronously (what [`Teacher::label`] resolves to).
    pub fn label_batch(&mut self, queries: &[Query]) -> Result<Vec<LabelRecord>, TeacherError> {
        for (key, eps) in [("eps_skip", self.noise.eps_skip), ("eps_equal", self.noise.eps_equal)] {
            if eps > 0.0 && self.margin.is_none() {
                return Err(TeacherError::MarginNotSet { teacher: self.name.clone(), key });
            }
        }
        for q in queries {
            q.validate()?;
        }
        Ok(queries.iter().map(|q| self.label_one(q)).collect())
    }

    fn label_one(&mut self, q: &Query) -> LabelRecord {
        let n = &self.noise;
        let u_bt = self.rng.next_f64();
        let u_mistake = self.rng.next_f64();
        let (r1, r2) = (q.first_return(), q.second_return());
        let thres_skip = self.skip_threshold();
        let label = if thres_skip > 0.0 && r1.max(r2) <= thres_skip {
            Label::Skip
        } else {
            let d1 = discounted_return(&q.first_rewards, n.gamma);
            let d2 = discounted_return(&q.second_rewards, n.gamma);
            let mut label = if n.beta.is_finite() {
                if u_bt < sigmoid(n.beta * (d2 - d1)) {
                    Label::Second
                } else {
                    Label::First
                }
            } else if d1 < d2 {
                Label::Second
            } else {
                Label::First
            };
            if u_mistake < n.eps_mistake {
                label = label.flipped();
            }
            if (r1 - r2).abs() < self.equal_threshold() {
                label = Label::Equal;
            }
            label
        };
        LabelRecord::new(q, label, self.name.as_str())
    }
}

impl Teacher for ScriptedTeacher {
    fn name(&self) -> &str {
        &self.name
    }

    fn set_margin(&mut self, margin: f64) -> Result<(), TeacherError> {
        ScriptedTeacher::set_margin(self, margin)
    }

    fn label<'a>(&'a mut self, queries: &'a [Query]) -> LabelFuture<'a> {
        Box::pin(async move { self.label_batch(queries) })
    }

    fn save_state(&self) -> Vec<u64> {
        self.rng.state().to_vec()
    }

    fn load_state(&mut self, state: &[u64]) -> Result<(), TeacherError> {
        let rng = <[u64; 4]>::try_from(state).ok().and_then(Xoshiro256PlusPlus::from_state);
        self.rng = rng.ok_or_else(|| TeacherError::Backend {
            teacher: self.name.clone(),
            message: format!("a saved random state is 4 non-zero words, got {state:?}"),
        })?;
        Ok(())
    }
}

#[cfg(test)]
mod state_tests {
    use super::*;

    #[test]
    fn saved_state_resumes_the_label_stream_exactly() {
        let queries: Vec<Query> = (0..40)
            .map(|i| Query::new(i, 2 * i, 2 * i + 1, vec![1.0], vec![1.0 + (i % 3) as f32 * 0.01], "t"))
            .collect();
        let mut whole = ScriptedTeacher::from_preset(Preset::Mistake, 3);
        let all = whole.label_batch(&queries).unwrap();
        let mut first = ScriptedTeacher::from_preset(Preset::Mistake, 3);
        let head = first.label_batch(&queries[..17]).unwrap();
        let mut resumed = ScriptedTeacher::from_preset(Preset::Mistake, 3);
        Teacher::load_state(&mut resumed, &Teacher::save_state(&first)).unwrap();
        let tail = resumed.label_batch(&queries[17..]).unwrap();
        let labels = |rs: &[LabelRecord]| rs.iter().map(|r| r.label).collect::<Vec<_>>();
        assert_eq!(labels(&all), [labels(&head), labels(&tail)].concat());
        assert!(Teacher::load_state(&mut resumed, &[0, 0, 0, 0]).is_err());
        assert!(Teacher::load_state(&mut resumed, &[1, 2]).is_err());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic test data (independent of the teacher's stream).
    struct Lcg(u64);
    impl Lcg {
        fn uniform(&mut self) -> f64 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    fn query(id: u64, first: Vec<f32>, second: Vec<f32>) -> Query {
        Query::new(id, 2 * id, 2 * id + 1, first, second, "lift the object")
    }

    fn teacher(config: ScriptedTeacherConfig) -> ScriptedTeacher {
        ScriptedTeacher::new(&config).unwrap()
    }

    /// 5000 single-step queries with returns in [0, 10) and |R1 - R2| >= 1.
    fn clear_margin_queries(n: u64) -> Vec<Query> {
        let mut g = Lcg(42);
        (0..n)
            .map(|i| {
                let a = (g.uniform() * 9.0) as f32;
                let b = a + 1.0 + (g.uniform() * (9.0 - f64::from(a))) as f32;
                if g.uniform() < 0.5 {
                    query(i, vec![a], vec![b])
                } else {
                    query(i, vec![b], vec![a])
                }
            })
            .collect()
    }

    #[test]
    fn presets_have_bpref_values() {
        let m = |p: Preset| p.noise_model();
        let o = m(Preset::Oracle);
        assert_eq!(o, NoiseModel { beta: f64::INFINITY, gamma: 1.0, eps_mistake: 0.0, eps_skip: 0.0, eps_equal: 0.0 });
        assert_eq!(m(Preset::Mistake), NoiseModel { eps_mistake: 0.1, ..o });
        assert_eq!(m(Preset::Noisy), NoiseModel { beta: 1.0, ..o });
        assert_eq!(m(Preset::Skip), NoiseModel { eps_skip: 0.1, ..o });
        assert_eq!(m(Preset::Myopic), NoiseModel { gamma: 0.9, ..o });
        assert_eq!(m(Preset::Equal), NoiseModel { eps_equal: 0.1, ..o });
        for p in Preset::ALL {
            assert_eq!(p.name().parse::<Preset>().unwrap(), p);
            assert_eq!(serde_json::to_string(&p).unwrap(), format!("\"{}\"", p.name()));
            p.noise_model().validate().unwrap();
            assert_eq!(ScriptedTeacher::from_preset(p, 0).name(), format!("scripted:{p}"));
        }
        let err = "perfect".parse::<Preset>().unwrap_err();
        assert_eq!(err.key(), "preset");
        assert!(err.to_string().contains("oracle, mistake, noisy, skip, myopic, equal"), "{err}");
    }

    #[test]
    fn default_config_is_the_oracle() {
        let c = ScriptedTeacherConfig::default();
        assert_eq!(c.preset, Preset::Oracle);
        assert_eq!(c.seed, 0);
        assert_eq!(c.noise_model().unwrap(), NoiseModel::ORACLE);
        let parsed: ScriptedTeacherConfig = toml::from_str("").unwrap();
        assert_eq!(parsed, c);
        assert_eq!(c.teacher_name(), "scripted:oracle");
    }

    #[test]
    fn config_parses_overrides_and_rejects_unknown_keys() {
        let c: ScriptedTeacherConfig =
            toml::from_str("preset = \"noisy\"\nbeta = inf\neps_mistake = 0.2\nseed = 3").unwrap();
        assert_eq!(c.preset, Preset::Noisy);
        let m = c.noise_model().unwrap();
        assert_eq!(m.beta, f64::INFINITY);
        assert_eq!(m.eps_mistake, 0.2);
        assert_eq!(c.teacher_name(), "scripted:noisy+beta=inf,eps_mistake=0.2");
        // An override equal to the preset's value does not change the name.
        let same =
            ScriptedTeacherConfig { eps_mistake: Some(0.1), ..ScriptedTeacherConfig::preset(Preset::Mistake, 0) };
        assert_eq!(same.teacher_name(), "scripted:mistake");

        let err = toml::from_str::<ScriptedTeacherConfig>("eps_mistakes = 0.1").unwrap_err();
        assert!(err.to_string().contains("eps_mistakes"), "{err}");
        let err = serde_json::from_str::<ScriptedTeacherConfig>(r#"{"preset":"oracel"}"#).unwrap_err();
        assert!(err.to_string().contains("oracel"), "{err}");
    }

    #[test]
    fn validation_errors_name_the_key_and_range() {
        let base = ScriptedTeacherConfig::default();
        let cases: [(ScriptedTeacherConfig, &str, &str); 8] = [
            (ScriptedTeacherConfig { beta: Some(0.0), ..base.clone() }, "beta", "greater than 0"),
            (ScriptedTeacherConfig { beta: Some(-1.0), ..base.clone() }, "beta", "inf"),
            (ScriptedTeacherConfig { beta: Some(f64::NAN), ..base.clone() }, "beta", "greater than 0"),
            (ScriptedTeacherConfig { gamma: Some(1.5), ..base.clone() }, "gamma", "at most 1"),
            (ScriptedTeacherConfig { gamma: Some(0.0), ..base.clone() }, "gamma", "greater than 0"),
            (ScriptedTeacherConfig { eps_mistake: Some(-0.1), ..base.clone() }, "eps_mistake", "0 to 1"),
            (ScriptedTeacherConfig { eps_skip: Some(2.0), ..base.clone() }, "eps_skip", "0 to 1"),
            (ScriptedTeacherConfig { eps_equal: Some(f64::INFINITY), ..base.clone() }, "eps_equal", "0 to 1"),
        ];
        for (config, key, allowed) in cases {
            let err = config.validate().unwrap_err();
            assert_eq!(err.key(), key);
            let msg = err.to_string();
            assert!(msg.contains(&format!("key `{key}`")) && msg.contains(allowed), "{msg}");
            assert!(ScriptedTeacher::new(&config).is_err());
        }
        ScriptedTeacherConfig { beta: Some(0.5), gamma: Some(1.0), eps_skip: Some(1.0), ..base }.validate().unwrap();
    }

    #[test]
    fn oracle_prefers_the_larger_return() {
        let qs = clear_margin_queries(2000);
        let records = ScriptedTeacher::from_preset(Preset::Oracle, 1).label_batch(&qs).unwrap();
        assert_eq!(records.len(), qs.len());
        for (q, r) in qs.iter().zip(&records) {
            assert_eq!((r.query_id, r.first_index, r.second_index), (q.query_id, q.first_index, q.second_index));
            assert_eq!(r.agrees, Some(true));
            assert_eq!(r.label, r.ground_truth);
            assert_eq!(r.teacher, "scripted:oracle");
            assert_eq!((r.raw_stage1.as_deref(), r.raw_stage2.as_deref()), (None, None));
        }
        // Ties go to First (BPref: label = 1 * (R1 < R2)); no ground truth to agree with.
        let tie = ScriptedTeacher::from_preset(Preset::Oracle, 1)
            .label_batch(&[query(0, vec![0.0, 0.0], vec![0.0, 0.0])])
            .unwrap();
        assert_eq!((tie[0].label, tie[0].ground_truth, tie[0].agrees), (Label::First, Label::Equal, None));
    }

    #[test]
    fn mistake_flips_ten_percent() {
        let qs = clear_margin_queries(5000);
        let records = ScriptedTeacher::from_preset(Preset::Mistake, 7).label_batch(&qs).unwrap();
        let wrong = records.iter().filter(|r| r.agrees == Some(false)).count();
        assert!(records.iter().all(|r| r.agrees.is_some()));
        let rate = wrong as f64 / records.len() as f64;
        assert!((rate - 0.1).abs() <= 0.02, "flip rate {rate}");
        // Every disagreement is exactly a flip of the ground truth.
        assert!(records.iter().filter(|r| r.agrees == Some(false)).all(|r| r.label == r.ground_truth.flipped()));
    }

    #[test]
    fn equal_exactly_below_threshold() {
        let mut t = teacher(ScriptedTeacherConfig::preset(Preset::Equal, 0));
        let qs = [query(0, vec![0.0], vec![0.0])];
        assert!(matches!(t.label_batch(&qs), Err(TeacherError::MarginNotSet { key: "eps_equal", .. })));
        t.set_margin(10.0).unwrap(); // threshold 0.1 * 10 = 1
        assert_eq!(t.equal_threshold(), 1.0);
        let mut g = Lcg(5);
        let mut qs: Vec<Query> =
            (0..3000).map(|i| query(i, vec![(g.uniform() * 4.0) as f32], vec![(g.uniform() * 4.0) as f32])).collect();
        // Exactly at the threshold is not equal (strict <), just below is.
        qs.push(query(9000, vec![3.0], vec![2.0]));
        qs.push(query(9001, vec![2.0], vec![3.0]));
        qs.push(query(9002, vec![2.0], vec![2.999_999]));
        let records = t.label_batch(&qs).unwrap();
        let mut equal = 0;
        for r in &records {
            let below = (r.first_return - r.second_return).abs() < 1.0;
            assert_eq!(r.label == Label::Equal, below, "{r:?}");
            if below {
                equal += 1;
                assert_eq!(r.agrees, None);
            } else {
                assert_eq!(r.label, r.ground_truth);
            }
        }
        assert!(equal > 1000, "{equal}");
        assert_eq!(records[3000].label, Label::First);
        assert_eq!(records[3001].label, Label::Second);
        assert_eq!(records[3002].label, Label::Equal);
    }

    #[test]
    fn skip_where_both_returns_at_or_below_threshold() {
        let mut t = teacher(ScriptedTeacherConfig::preset(Preset::Skip, 0));
        assert!(matches!(
            t.label_batch(&[query(0, vec![0.0], vec![0.0])]),
            Err(TeacherError::MarginNotSet { key: "eps_skip", .. })
        ));
        t.set_margin(20.0).unwrap(); // threshold 0.1 * 20 = 2
        assert_eq!(t.skip_threshold(), 2.0);
        let mut g = Lcg(9);
        let mut qs: Vec<Query> = (0..3000)
            .map(|i| {
                let r = |g: &mut Lcg| vec![(g.uniform() * 2.5) as f32, (g.uniform() * 2.5) as f32];
                query(i, r(&mut g), r(&mut g))
            })
            .collect();
        qs.push(query(9000, vec![1.0, 1.0], vec![0.5, -3.0])); // max exactly 2: skipped
        qs.push(query(9001, vec![1.0, 1.0], vec![0.5, 1.75])); // max 2.25: kept
        let records = t.label_batch(&qs).unwrap();
        let mut skipped = 0;
        for r in &records {
            let skip = r.first_return.max(r.second_return) <= 2.0;
            assert_eq!(r.label == Label::Skip, skip, "{r:?}");
            if skip {
                skipped += 1;
                assert_eq!(r.agrees, None);
                assert_eq!(r.label.as_i8(), -1);
            } else if r.ground_truth != Label::Equal {
                assert_eq!(r.agrees, Some(true));
            }
        }
        assert!(skipped > 100 && skipped < 1000, "{skipped}"); // P(skip) = 0.32^2 ~ 0.1
        assert_eq!(records[3000].label, Label::Skip);
        assert_eq!(records[3001].label, Label::Second);

        // A zero or negative margin turns skipping off (BPref: `if thres_skip > 0`).
        t.set_margin(-5.0).unwrap();
        let low = t.label_batch(&[query(0, vec![-1.0], vec![-2.0])]).unwrap();
        assert_eq!(low[0].label, Label::First);
        assert!(t.set_margin(f64::NAN).is_err());
    }

    #[test]
    fn myopic_weights_follow_gamma_power() {
        let w = myopic_weights(0.9, 5);
        let expect = [0.9f64.powi(4), 0.9f64.powi(3), 0.81, 0.9, 1.0];
        for (a, b) in w.iter().zip(expect) {
            assert!((a - b).abs() < 1e-12, "{w:?}");
        }
        assert_eq!(myopic_weights(0.5, 1), vec![1.0]);

        // discounted_return equals both the weighted sum and BPref's in-place loop
        // (for index in range(L - 1): r[:index + 1] *= gamma).
        let mut g = Lcg(3);
        for len in 1..12 {
            let r: Vec<f32> = (0..len).map(|_| (g.uniform() * 2.0 - 1.0) as f32).collect();
            let weighted: f64 = r.iter().zip(myopic_weights(0.9, len)).map(|(&x, w)| f64::from(x) * w).sum();
            let mut bpref: Vec<f64> = r.iter().map(|&x| f64::from(x)).collect();
            for index in 0..len.saturating_sub(1) {
                for x in &mut bpref[..=index] {
                    *x *= 0.9;
                }
            }
            let d = discounted_return(&r, 0.9);
            assert!((d - weighted).abs() < 1e-9 && (d - bpref.iter().sum::<f64>()).abs() < 1e-9);
            let plain = Query::new(0, 0, 0, r.clone(), r.clone(), "").first_return();
            assert_eq!(discounted_return(&r, 1.0).to_bits(), plain.to_bits());
        }

        // The myopic teacher prefers the late reward; ground truth the early one.
        let q = query(0, vec![1.0, 0.0, 0.0, 0.0, 0.0], vec![0.0, 0.0, 0.0, 0.0, 0.8]);
        let oracle = ScriptedTeacher::from_preset(Preset::Oracle, 0).label_batch(std::slice::from_ref(&q)).unwrap();
        let myopic = ScriptedTeacher::from_preset(Preset::Myopic, 0).label_batch(&[q]).unwrap();
        assert_eq!(oracle[0].label, Label::First);
        assert_eq!((myopic[0].label, myopic[0].agrees), (Label::Second, Some(false)));
        assert_eq!((myopic[0].first_return, myopic[0].second_return), (1.0, f64::from(0.8f32)));
    }

    #[test]
    fn finite_beta_gives_bradley_terry_probabilities() {
        let n = 5000;
        for (beta, d) in [(1.0, 0.0f32), (1.0, 1.0), (1.0, -2.0), (2.5, 0.4), (0.3, 3.0)] {
            let config = ScriptedTeacherConfig { beta: Some(beta), ..ScriptedTeacherConfig::preset(Preset::Noisy, 11) };
            let qs: Vec<Query> = (0..n).map(|i| query(i, vec![1.0 + d], vec![1.0])).collect();
            let records = teacher(config).label_batch(&qs).unwrap();
            let first = records.iter().filter(|r| r.label == Label::First).count() as f64 / n as f64;
            let r1_minus_r2 = f64::from(1.0 + d) - 1.0;
            let p = 1.0 / (1.0 + (-beta * r1_minus_r2).exp());
            assert!((first - p).abs() < 0.025, "beta {beta} d {d}: {first} vs {p}");
        }
        // Bradley-Terry uses the myopic returns when gamma < 1.
        let config = ScriptedTeacherConfig { gamma: Some(0.5), ..ScriptedTeacherConfig::preset(Preset::Noisy, 2) };
        let qs: Vec<Query> = (0..n).map(|i| query(i, vec![2.0, 0.0], vec![0.0, 1.0])).collect();
        let records = teacher(config).label_batch(&qs).unwrap();
        let first = records.iter().filter(|r| r.label == Label::First).count() as f64 / n as f64;
        assert!((first - 0.5).abs() < 0.025, "{first}"); // D1 = 1 = D2
    }

    #[test]
    fn deterministic_given_seed() {
        let qs: Vec<Query> = (0..500).map(|i| query(i, vec![1.0], vec![1.2])).collect();
        let run = |seed| teacher(ScriptedTeacherConfig::preset(Preset::Noisy, seed)).label_batch(&qs).unwrap();
        assert_eq!(run(4), run(4));
        assert_ne!(run(4), run(5));
        // Two batches continue one stream: same as one batch of both.
        let mut t = teacher(ScriptedTeacherConfig::preset(Preset::Noisy, 4));
        let mut halves = t.label_batch(&qs[..200]).unwrap();
        halves.extend(t.label_batch(&qs[200..]).unwrap());
        assert_eq!(halves, run(4));
    }

    #[test]
    fn invalid_queries_are_rejected_without_drawing() {
        let mut t = ScriptedTeacher::from_preset(Preset::Noisy, 0);
        let good = query(1, vec![1.0], vec![1.1]);
        for bad in [
            query(7, vec![], vec![]),
            query(7, vec![1.0], vec![1.0, 2.0]),
            query(7, vec![f32::NAN], vec![1.0]),
            query(7, vec![1.0], vec![f32::INFINITY]),
        ] {
            let err = t.label_batch(&[good.clone(), bad]).unwrap_err();
            assert!(matches!(err, TeacherError::InvalidQuery { query_id: 7, .. }), "{err}");
        }
        let fresh = ScriptedTeacher::from_preset(Preset::Noisy, 0).label_batch(std::slice::from_ref(&good)).unwrap();
        assert_eq!(t.label_batch(&[good]).unwrap(), fresh);
    }

    #[test]
    fn margin_helper_matches_bpref() {
        // mean(avg_train_true_return) * segment / max_episode_steps
        assert_eq!(bpref_margin(&[100.0, 200.0, 300.0], 50, 500), Some(20.0));
        assert_eq!(bpref_margin(&[], 50, 500), None);
        assert_eq!(bpref_margin(&[1.0], 50, 0), None);
    }

    #[test]
    fn labels_and_records_serialize() {
        assert_eq!([Label::First, Label::Second, Label::Equal, Label::Skip].map(Label::as_i8), [0, 1, -1, -1]);
        let r = LabelRecord::new(&query(3, vec![1.0, 2.0], vec![0.5, 0.5]), Label::Equal, "scripted:equal");
        assert_eq!((r.first_return, r.second_return, r.ground_truth, r.agrees), (3.0, 1.0, Label::First, None));
        let json = serde_json::to_string(&r).unwrap();
        assert!(json.contains(r#""label":"equal""#), "{json}");
        assert_eq!(serde_json::from_str::<LabelRecord>(&json).unwrap(), r);
    }
}
