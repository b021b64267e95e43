//! The content-addressed answer cache: one JSON file per query, written atomically.
//!
//! Key: the lower-case sha256 hex of, in this order, each field as its byte length
//! (u64 little-endian) then its bytes: the format tag `bigrasp-vlm-cache-v1`, the
//! endpoint URL (`{base_url}/chat/completions`), the model, the generation settings
//! (`temperature=<t or "unset">;max_tokens=<n>;detail=<d>`), the rendered system
//! text, the three rendered stage-1 texts, the rendered stage-2 text with
//! `{stage1_answer}` left in place, the first image's bytes and the second's. The
//! key never depends on the API key, and no entry contains it.
//!
//! Entry: `<cache_dir>/<key>.json`, a [`CacheEntry`], written to a temporary file
//! in the same directory and renamed into place, so a crash never leaves half an
//! entry. Only completed two-stage exchanges are stored (parsed or not; the parser
//! runs again on a hit, so a better parser applies to old entries); failures and
//! budget skips are not. An unreadable or corrupt entry counts as a miss and is
//! overwritten.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::prompt::RenderedPrompts;

/// What one cache file holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CacheEntry {
    /// Always 1.
    pub format: u32,
    /// The entry's key (its file name).
    pub key: String,
    pub endpoint: String,
    pub model: String,
    /// The model's stage-1 and stage-2 replies.
    pub raw_stage1: String,
    pub raw_stage2: String,
    /// Tokens the original queries used (both stages).
    pub prompt_tokens: u64,
    pub completion_tokens: u64,
    /// Unix time the entry was written.
    pub created_unix_s: u64,
}

/// The fields of the cache key.
pub struct KeyInput<'a> {
    pub endpoint: &'a str,
    pub model: &'a str,
    pub generation: &'a str,
    pub prompts: &'a RenderedPrompts,
    pub first_image: &'a [u8],
    pub second_image: &'a [u8],
}

/// The sha256 hex key of one query (see the module docs).
pub fn cache_key(k: &KeyInput<'_>) -> String {
    let mut h = Sha256::new();
    let stage2 = k.prompts.stage2_template();
    let fields: [&[u8]; 11] = [
        b"bigrasp-vlm-cache-v1",
        k.endpoint.as_bytes(),
        k.model.as_bytes(),
        k.generation.as_bytes(),
        k.prompts.system.as_bytes(),
        k.prompts.before_first_image.as_bytes(),
        k.prompts.before_second_image.as_bytes(),
        k.prompts.question.as_bytes(),
        stage2.as_bytes(),
        k.first_image,
        k.second_image,
    ];
    for f in fields {
        h.update((f.len() as u64).to_le_bytes());
        h.update(f);
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// The cache directory.
#[derive(Debug)]
pub struct Cache {
    dir: PathBuf,
    tmp_counter: AtomicU64,
}

impl Cache {
    /// A cache in `dir` (created on the first write).
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        Self { dir: dir.into(), tmp_counter: AtomicU64::new(0) }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The file of `key`.
    pub fn path(&self, key: &str) -> PathBuf {
        self.dir.join(format!("{key}.json"))
    }

    /// The entry of `key`, None when absent, unreadable or not an entry of `key`.
    pub fn get(&self, key: &str) -> Option<CacheEntry> {
        let text = std::fs::read_to_string(self.path(key)).ok()?;
        match serde_json::from_str::<CacheEntry>(&text) {
            Ok(e) if e.format == 1 && e.key == key => Some(e),
            Ok(_) | Err(_) => {
                tracing::warn!(key, "vlm cache: ignoring a corrupt entry");
                None
            }
        }
    }

    /// Write `entry` atomically (temporary file + rename).
    pub fn put(&self, entry: &CacheEntry) -> std::io::Result<()> {
        std::fs::create_dir_all(&self.dir)?;
        let n = self.tmp_counter.fetch_add(1, Ordering::Relaxed);
        let tmp = self.dir.join(format!(".{}.{}.{n}.tmp", entry.key, std::process::id()));
        let result = (|| {
            let mut f = std::fs::File::create(&tmp)?;
            f.write_all(serde_json::to_string_pretty(entry).map_err(std::io::Error::other)?.as_bytes())?;
            f.write_all(b"\n")?;
            f.sync_all()?;
            drop(f);
            std::fs::rename(&tmp, self.path(&entry.key))
        })();
        if result.is_err() {
            let _ = std::fs::remove_file(&tmp);
        }
        result
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::prompt::PromptTemplates;

    #[test]
    fn key_depends_on_every_field_and_entries_round_trip() {
        let p =
            PromptTemplates::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../pipelines/prompts/rl_vlm_f.toml"))
                .unwrap();
        let r = p.render("push", None);
        let r2 = p.render("pull", None);
        let k = |endpoint, model, prompts, a: &[u8], b: &[u8]| {
            cache_key(&KeyInput { endpoint, model, generation: "g", prompts, first_image: a, second_image: b })
        };
        let base = k("u", "m", &r, b"a", b"b");
        assert_eq!(base.len(), 64);
        assert_eq!(base, k("u", "m", &r, b"a", b"b"));
        assert_ne!(base, k("v", "m", &r, b"a", b"b"));
        assert_ne!(base, k("u", "n", &r, b"a", b"b"));
        assert_ne!(base, k("u", "m", &r2, b"a", b"b"));
        assert_ne!(base, k("u", "m", &r, b"b", b"a"));
        assert_ne!(base, k("u", "m", &r, b"ab", b""));

        let dir = tempfile::tempdir().unwrap();
        let cache = Cache::new(dir.path().join("c"));
        assert!(cache.get(&base).is_none());
        let e = CacheEntry {
            format: 1,
            key: base.clone(),
            endpoint: "u".into(),
            model: "m".into(),
            raw_stage1: "s1".into(),
            raw_stage2: "1".into(),
            prompt_tokens: 3,
            completion_tokens: 4,
            created_unix_s: 0,
        };
        cache.put(&e).unwrap();
        assert_eq!(cache.get(&base), Some(e));
        let names: Vec<_> = std::fs::read_dir(cache.dir()).unwrap().map(|d| d.unwrap().file_name()).collect();
        assert_eq!(names, vec![std::ffi::OsString::from(format!("{base}.json"))]);
        std::fs::write(cache.path(&base), "{not json").unwrap();
        assert!(cache.get(&base).is_none());
    }
}
