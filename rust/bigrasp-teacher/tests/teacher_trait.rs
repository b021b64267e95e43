//! The Teacher trait is object-safe and usable from tokio: a `Box<dyn Teacher>`
//! chosen at run time, moved into a spawned task, labelling there.

use bigrasp_teacher::{Label, Preset, Query, ScriptedTeacher, ScriptedTeacherConfig, Teacher};

fn queries() -> Vec<Query> {
    (0..100).map(|i| Query::new(i, i, i + 100, vec![1.0, 2.0], vec![0.0, i as f32 * 0.1], "stack the cubes")).collect()
}

fn make(preset: &str) -> Box<dyn Teacher> {
    let config = ScriptedTeacherConfig::preset(preset.parse::<Preset>().unwrap(), 1);
    Box::new(ScriptedTeacher::new(&config).unwrap())
}

#[test]
fn boxed_teacher_in_a_tokio_task() {
    let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
    let records = rt.block_on(async {
        let mut teacher = make("equal");
        teacher.set_margin(5.0).unwrap(); // equal threshold 0.5
        let handle = tokio::spawn(async move {
            let qs = queries();
            let records = teacher.label(&qs).await;
            (teacher, records)
        });
        let (teacher, records) = handle.await.unwrap();
        assert_eq!(teacher.name(), "scripted:equal");
        records.unwrap()
    });
    assert_eq!(records.len(), 100);
    for r in &records {
        let diff = (r.first_return - r.second_return).abs();
        let expect = if diff < 0.5 {
            Label::Equal
        } else if r.first_return > r.second_return {
            Label::First
        } else {
            Label::Second
        };
        assert_eq!(r.label, expect, "{r:?}");
    }

    // The same batch through the synchronous API gives the same records.
    let mut direct = ScriptedTeacher::from_preset(Preset::Equal, 1);
    direct.set_margin(5.0).unwrap();
    assert_eq!(direct.label_batch(&queries()).unwrap(), records);
}

#[test]
fn teachers_in_a_vec_of_trait_objects() {
    let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
    let mut teachers: Vec<Box<dyn Teacher>> = ["oracle", "mistake", "noisy", "myopic"].into_iter().map(make).collect();
    let qs = queries();
    rt.block_on(async {
        for t in &mut teachers {
            let records = t.label(&qs).await.unwrap();
            assert_eq!(records.len(), qs.len());
            assert!(records.iter().all(|r| r.teacher == t.name()));
        }
    });
}
