//! Property tests: the config parser and the `--set` override parser return an error,
//! never panic, on arbitrary input.

use std::path::Path;

use proptest::prelude::*;

const SMOKE: &str = include_str!("../../../pipelines/smoke.toml");

/// Config-like text: keys, values and punctuation the parser sees in real files.
fn toml_like() -> impl Strategy<Value = String> {
    let token = prop_oneof![
        Just("[task]\n".to_string()),
        Just("[ppo]\n".to_string()),
        Just("[train]\n".to_string()),
        Just("num_envs = ".to_string()),
        Just("learning_rate = ".to_string()),
        Just("name = ".to_string()),
        Just("hidden_sizes = [".to_string()),
        Just("]\n".to_string()),
        Just("\"two_robot_pick_cube\"\n".to_string()),
        Just("1e308\n".to_string()),
        Just("-1\n".to_string()),
        Just("nan\n".to_string()),
        Just("18446744073709551616\n".to_string()),
        "[a-z_.]{1,12} = [0-9a-z\".\\[\\]-]{0,8}\n",
        any::<String>(),
    ];
    proptest::collection::vec(token, 0..24).prop_map(|t| t.concat())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    #[test]
    fn config_parser_never_panics(text in toml_like()) {
        let _ = bigrasp_config::parse(&text, Path::new("fuzz.toml"), &[]);
    }

    #[test]
    fn arbitrary_bytes_never_panic(text in any::<String>()) {
        let _ = bigrasp_config::parse(&text, Path::new("fuzz.toml"), &[]);
    }

    #[test]
    fn override_parser_never_panics(
        key in prop_oneof!["[a-z_.]{0,30}", any::<String>(), Just("task.num_envs".to_string()), Just("ppo.hidden_sizes".to_string())],
        value in prop_oneof![any::<String>(), "[0-9e.+-]{0,12}", "\\[[0-9, ]{0,12}\\]?", Just("\"x".to_string())],
        sep in prop_oneof![Just("="), Just(""), Just("=="), Just(" = ")],
    ) {
        let arg = format!("{key}{sep}{value}");
        let _ = bigrasp_config::parse(SMOKE, Path::new("pipelines/smoke.toml"), std::slice::from_ref(&arg));
        let mut table = toml::Table::new();
        let _ = bigrasp_config::apply_override(&mut table, &arg);
    }
}
