//! The tabletop benchmark: determinism, shared physics across embodiments (ground-truth
//! counterfactuals), scripted success, split axes, and the dataset it writes.

#![allow(clippy::unwrap_used)] // helpers of integration tests, not request paths

use wmunit_data::lerobot::{LeRobotDataset, Version};
use wmunit_data::tabletop::{
    COLOURS, Config, GenRequest, Kind, Shape, Split, Task, Texture, VIDEO_KEY, agent_for,
    counterfactual, generate, read_records, simulate, write_dataset,
};
use wmunit_data::{LoadedEpisode, Normalizer, Registry};

#[test]
fn same_seed_same_bytes() {
    let c = Config::default();
    for kind in [Kind::Human, Kind::Humanoid] {
        let (a, b) = (
            generate(3, Split::Train, 5, kind, &c),
            generate(3, Split::Train, 5, kind, &c),
        );
        assert_eq!(a.frames, b.frames);
        assert_eq!(a.states, b.states);
        assert_eq!(a.actions, b.actions);
    }
    assert_ne!(
        generate(3, Split::Train, 6, Kind::Human, &c).frames,
        generate(3, Split::Train, 5, Kind::Human, &c).frames
    );
}

#[test]
fn both_embodiments_move_the_world_identically() {
    let c = Config::default();
    for i in 0..6 {
        let h = generate(11, Split::Train, i, Kind::Human, &c);
        let r = generate(11, Split::Train, i, Kind::Humanoid, &c);
        assert_eq!(
            h.trajectory, r.trajectory,
            "episode {i}: scene, effector path and object motion are shared"
        );
        assert_eq!(
            (h.states.len() / 8, r.states.len() / 5),
            (h.frames.len(), r.frames.len())
        );
        assert_ne!(h.frames, r.frames, "the bodies look different");
        // Actions are the next state (the last repeats).
        assert_eq!(h.actions[..8 * (h.frames.len() - 1)], h.states[8..]);
        // Counterfactual from recorded (f32) states reproduces the other embodiment's video.
        let from = agent_for(Kind::Human, 11, Split::Train, i, &c);
        let to = agent_for(Kind::Humanoid, 11, Split::Train, i, &c);
        let cf = counterfactual(&h.trajectory.scene, &h.states, &from, &to, &c);
        assert_eq!(cf.frames.len(), r.frames.len());
        let mut max_diff = 0u8;
        for (a, b) in cf.frames.iter().zip(&r.frames) {
            for (x, y) in a.as_raw().iter().zip(b.as_raw()) {
                max_diff = max_diff.max(x.abs_diff(*y));
            }
        }
        assert!(
            max_diff <= 2,
            "episode {i}: counterfactual differs by {max_diff} levels"
        );
    }
}

#[test]
fn scripted_demonstrations_succeed() {
    let c = Config::default();
    let (mut pick, mut push, mut ok) = (0, 0, 0);
    for i in 0..60 {
        let t = simulate(1, Split::Train, i, &c);
        match t.scene.task {
            Task::PickPlace { .. } => pick += 1,
            Task::Push { .. } => push += 1,
        }
        ok += usize::from(t.success);
        assert!(
            t.effectors.len() > 15 && t.effectors.len() <= c.max_frames,
            "episode {i}: {} frames",
            t.effectors.len()
        );
    }
    assert!(
        pick > 15 && push > 10,
        "task mix {pick} pick-place / {push} push"
    );
    assert!(ok >= 54, "only {ok}/60 scripted episodes succeed");
}

#[test]
fn splits_vary_one_axis() {
    let c = Config::default();
    for i in 0..30 {
        let train = simulate(2, Split::Train, i, &c).scene;
        assert!(
            train
                .objects
                .iter()
                .all(|o| o.colour < 6 && Shape::SEEN.contains(&o.shape))
        );
        assert!(Texture::SEEN.contains(&train.texture));
        let colour = simulate(2, Split::UnseenColour, i, &c).scene;
        assert!(colour.objects[0].colour >= 6 && colour.objects[1..].iter().all(|o| o.colour < 6));
        assert!(
            colour
                .describe()
                .contains(COLOURS[colour.objects[0].colour].0)
        );
        assert!(Texture::UNSEEN.contains(&simulate(2, Split::UnseenTexture, i, &c).scene.texture));
        assert!(
            Shape::UNSEEN.contains(&simulate(2, Split::UnseenShape, i, &c).scene.objects[0].shape)
        );
        let combo = simulate(2, Split::UnseenCombo, i, &c).scene;
        let Task::PickPlace { object, container } = combo.task else {
            panic!("unseen-combo is pick-and-place")
        };
        let held = |s: &wmunit_data::tabletop::Scene, o: usize, k: usize| {
            (s.objects[o].colour + 3 * s.containers[k].colour) % 6 == 1
        };
        assert!(held(&combo, object, container));
        if let Task::PickPlace { object, container } = train.task {
            assert!(!held(&train, object, container));
        }
    }
    assert_ne!(
        simulate(2, Split::Train, 0, &c).scene,
        simulate(2, Split::Test, 0, &c).scene
    );
}

#[test]
fn sizes_up_to_192x320() {
    let c = Config::default().with_size("192x320").unwrap();
    let e = generate(0, Split::Train, 0, Kind::Humanoid, &c);
    assert_eq!(e.frames[0].dimensions(), (320, 192));
    for bad in ["64", "63x64", "64x400", "32x160", "axb"] {
        let err = Config::default().with_size(bad).unwrap_err();
        assert!(err.contains(bad) && err.contains("HEIGHTxWIDTH"), "{err}");
    }
}

#[test]
fn generated_dataset_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("human");
    let request = GenRequest {
        out: out.clone(),
        kind: Kind::Human,
        split: Split::Test,
        episodes: 3,
        seed: 4,
        config: Config::default(),
        version: Version::V2_1,
    };
    let report = write_dataset(&request, |_| {}).unwrap();
    assert_eq!(report.episodes, 3);
    let ds = LeRobotDataset::open(&out).unwrap();
    assert_eq!(ds.info.total_frames, report.frames);
    assert_eq!(ds.info.robot_type.as_deref(), Some("tabletop_human"));
    assert_eq!(ds.info.splits.get("test").map(String::as_str), Some("0:3"));
    let records = read_records(&out).unwrap();
    assert_eq!(records.len(), 3);
    let registry = Registry::builtin();
    let norm = Normalizer::from_stats(
        registry.get("tabletop_human").unwrap(),
        ds.stats.get("observation.state"),
        ds.stats.get("action"),
        None,
    )
    .unwrap();
    let ep = LoadedEpisode::load(&ds, 2, VIDEO_KEY).unwrap();
    let direct = generate(4, Split::Test, 2, Kind::Human, &Config::default());
    assert_eq!(ep.episode.state, direct.states);
    assert_eq!(ds.episodes[2].tasks[0], direct.trajectory.scene.describe());
    assert_eq!(records[2].scene, direct.trajectory.scene);
    // Video frames survive H.264 closely (64×64, default quality).
    let mut se = 0.0;
    let mut n = 0.0;
    for (a, b) in ep.frames.iter().zip(&direct.frames) {
        for (x, y) in a.as_raw().iter().zip(b.as_raw()) {
            se += (f64::from(*x) - f64::from(*y)).powi(2);
            n += 1.0;
        }
    }
    let psnr = 10.0 * (255.0f64 * 255.0 / (se / n)).log10();
    assert!(psnr > 28.0, "decoded frames at {psnr:.1} dB");
    let windows = ep.windows(&norm, Default::default()).unwrap();
    assert_eq!(windows.len(), ep.len());
    assert_eq!(windows[0].embodiment_id, 10);
}
