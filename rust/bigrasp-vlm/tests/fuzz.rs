//! Property test: the VLM answer parser classifies any text, never panics, and
//! only ever returns a label of 0, 1 or -1.

use bigrasp_vlm::parse_answer;
use proptest::prelude::*;

fn answer_like() -> impl Strategy<Value = String> {
    let token = prop_oneof![
        Just("**".to_string()),
        Just("Image 1".to_string()),
        Just("Answer:".to_string()),
        Just("{\"label\": ".to_string()),
        Just("}".to_string()),
        Just("-1".to_string()),
        Just("0".to_string()),
        Just("1".to_string()),
        Just("２".to_string()),
        Just("\n".to_string()),
        "[ -~]{0,12}",
        any::<String>(),
    ];
    proptest::collection::vec(token, 0..16).prop_map(|t| t.concat())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 4000, ..ProptestConfig::default() })]

    #[test]
    fn parser_never_panics_and_labels_stay_in_range(text in answer_like()) {
        let parsed = parse_answer(&text);
        if let Some(label) = parsed.value {
            prop_assert!((-1..=1).contains(&label), "label {label} from {text:?}");
        }
    }
}
