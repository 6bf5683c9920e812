#![allow(clippy::unwrap_used)]
//! The world model's engine on tiny random checkpoints: checkpoints round-trip, rollouts are
//! deterministic per seed and independent of their batch companions, chunks arrive in order, and
//! every bad request is refused with the field named.

use burn::tensor::Device;
use wmunit_model::wm::tiny::{tiny_config, tiny_model, tiny_model_with, write_tiny_checkpoint};
use wmunit_model::wm::{
    CondMode, ContextSource, RolloutSpec, SceneState, SessionSpec, WmError, WorldModel,
};
use wmunit_video::Frame;

fn observation(seed: u8) -> Frame {
    Frame::from_fn(32, 32, |x, y| {
        image::Rgb([(x * 8) as u8 ^ seed, (y * 8) as u8, seed.wrapping_mul(3)])
    })
}

/// Largest per-pixel difference between two equally long videos, in 1/255 steps.
fn max_pixel_diff(a: &[Frame], b: &[Frame]) -> u8 {
    a.iter()
        .zip(b)
        .flat_map(|(a, b)| {
            a.as_raw()
                .iter()
                .zip(b.as_raw())
                .map(|(x, y)| x.abs_diff(*y))
        })
        .max()
        .unwrap()
}

fn spec(wm: &WorldModel, embodiment: &str, chunks: usize, seed: u64) -> RolloutSpec {
    let info = wm.info();
    let e = info
        .embodiments
        .iter()
        .find(|e| e.name == embodiment)
        .unwrap();
    let n = chunks * info.horizon * e.action_dim;
    RolloutSpec {
        observation: observation(seed as u8),
        embodiment: embodiment.into(),
        state: (0..e.state_dim).map(|i| 0.1 * i as f32).collect(),
        actions: (0..n).map(|i| ((i as f32) * 0.37).sin()).collect(),
        chunks,
        steps: None,
        guidance: None,
        seed,
        scene: None,
    }
}

#[test]
fn checkpoints_round_trip_and_rollouts_are_deterministic() {
    let device = Device::flex();
    for cond in [CondMode::Unit, CondMode::Raw] {
        let dir = tempfile::tempdir().unwrap();
        write_tiny_checkpoint(dir.path(), cond, 7).unwrap();
        let wm = WorldModel::load(dir.path(), &device).unwrap();
        assert_eq!(wm.config, tiny_config(cond));
        let mut order = Vec::new();
        let a = wm
            .rollout(vec![spec(&wm, "tabletop_human", 3, 1)], |r, c, f| {
                order.push((r, c, f.len()))
            })
            .unwrap();
        assert_eq!(order, vec![(0, 0, 4), (0, 1, 4), (0, 2, 4)]);
        assert_eq!(a[0].len(), 12);
        assert!(a[0].iter().all(|f| f.dimensions() == (32, 32)));
        let again = wm
            .rollout(vec![spec(&wm, "tabletop_human", 3, 1)], |_, _, _| {})
            .unwrap();
        assert_eq!(a, again, "{cond}: same seed, same frames");
        let other = wm
            .rollout(vec![spec(&wm, "tabletop_human", 3, 2)], |_, _, _| {})
            .unwrap();
        assert_ne!(
            a[0], other[0],
            "{cond}: another seed (and observation) differs"
        );
        // Saving the loaded model and loading it again changes nothing.
        let dir2 = tempfile::tempdir().unwrap();
        wm.save(dir2.path()).unwrap();
        let back = WorldModel::load(dir2.path(), &device).unwrap();
        let b = back
            .rollout(vec![spec(&wm, "tabletop_human", 3, 1)], |_, _, _| {})
            .unwrap();
        assert_eq!(a, b);
    }
}

#[test]
fn batching_does_not_change_a_rollout_and_mixed_requests_batch() {
    let device = Device::flex();
    let wm = tiny_model(CondMode::Unit, &device).unwrap();
    let alone = wm
        .rollout(vec![spec(&wm, "tabletop_humanoid", 2, 5)], |_, _, _| {})
        .unwrap();
    let mut guided = spec(&wm, "tabletop_human", 3, 9);
    guided.guidance = Some(3.0);
    let mut more_steps = spec(&wm, "tabletop_human", 1, 4);
    more_steps.steps = Some(3);
    let mut seen = Vec::new();
    let batch = wm
        .rollout(
            vec![spec(&wm, "tabletop_humanoid", 2, 5), guided, more_steps],
            |r, c, _| seen.push((r, c)),
        )
        .unwrap();
    assert_eq!(seen, vec![(0, 0), (1, 0), (2, 0), (0, 1), (1, 1), (1, 2)]);
    assert_eq!([batch[0].len(), batch[1].len(), batch[2].len()], [8, 12, 4]);
    let max_diff = max_pixel_diff(&alone[0], &batch[0]);
    assert!(
        max_diff <= 1,
        "batch companions changed the frames by {max_diff}/255"
    );
    // Guidance changes the result.
    let mut g1 = spec(&wm, "tabletop_human", 1, 9);
    g1.guidance = Some(1.0);
    let mut g3 = g1.clone();
    g3.guidance = Some(3.0);
    let out = wm.rollout(vec![g1, g3], |_, _, _| {}).unwrap();
    assert_ne!(out[0], out[1]);
}

fn field(e: WmError) -> String {
    match e {
        WmError::Invalid { field, .. } => field,
        other => panic!("expected a bad-request error, got {other}"),
    }
}

#[test]
fn bad_requests_name_their_field() {
    let device = Device::flex();
    let wm = tiny_model(CondMode::Raw, &device).unwrap();
    let base = spec(&wm, "tabletop_human", 2, 0);
    let mut cases: Vec<(&str, RolloutSpec)> = Vec::new();
    let mut s = base.clone();
    s.observation = Frame::new(64, 32);
    cases.push(("observation", s));
    let mut s = base.clone();
    s.embodiment = "octopus".into();
    cases.push(("embodiment", s));
    let mut s = base.clone();
    s.actions.pop();
    cases.push(("actions", s));
    let mut s = base.clone();
    s.actions[3] = f32::NAN;
    cases.push(("actions", s));
    let mut s = base.clone();
    s.state[0] = f32::INFINITY;
    cases.push(("state", s));
    let mut s = base.clone();
    s.state.push(0.0);
    cases.push(("state", s));
    let mut s = base.clone();
    s.chunks = 0;
    cases.push(("chunks", s));
    let mut s = base.clone();
    s.chunks = 9;
    cases.push(("chunks", s));
    let mut s = base.clone();
    s.steps = Some(0);
    cases.push(("steps", s));
    let mut s = base.clone();
    s.guidance = Some(f32::NAN);
    cases.push(("guidance", s));
    for (want, s) in cases {
        let e = wm.start(s).unwrap_err();
        let msg = e.to_string();
        assert_eq!(field(e), want, "{msg}");
    }
    // By id works like by name; per-chunk states are accepted.
    let mut s = base.clone();
    s.embodiment = "10".into();
    s.state = [base.state.clone(), base.state.clone()].concat();
    assert_eq!(wm.start(s).unwrap().chunks_total(), 2);
    // A raw checkpoint has no tokenizer to encode actions with.
    let e = wm.encode_actions("tabletop_human", &base.state, &base.actions[..32]);
    assert_eq!(field(e.unwrap_err()), "checkpoint");
}

#[test]
fn encode_actions_and_mismatched_checkpoints() {
    let device = Device::flex();
    let wm = tiny_model(CondMode::Unit, &device).unwrap();
    let s = spec(&wm, "tabletop_humanoid", 1, 0);
    let enc = wm
        .encode_actions("tabletop_humanoid", &s.state, &s.actions)
        .unwrap();
    assert_eq!(enc.features.len(), enc.queries * enc.dim);
    assert_eq!(enc.indices.len(), enc.queries * enc.levels);
    assert_eq!(
        (enc.queries, enc.dim),
        (wm.info().unit_queries, wm.info().unit_dim)
    );
    assert!(enc.features.iter().all(|x| x.is_finite()));

    // A config claiming another mode than its weights is refused at load.
    let dir = tempfile::tempdir().unwrap();
    write_tiny_checkpoint(dir.path(), CondMode::Raw, 0).unwrap();
    let path = dir.path().join("config.json");
    let text = std::fs::read_to_string(&path)
        .unwrap()
        .replace("\"raw\"", "\"unit\"");
    std::fs::write(&path, text).unwrap();
    let e = WorldModel::load(dir.path(), &device).err().unwrap();
    assert!(matches!(e, WmError::Checkpoint(_)), "{e}");
}

#[test]
fn temporally_compressed_autoencoders_generate_whole_chunks() {
    let device = Device::flex();
    for (cond, t) in [(CondMode::Unit, 4), (CondMode::Raw, 4), (CondMode::Raw, 2)] {
        let wm = tiny_model_with(cond, t, &device).unwrap();
        assert_eq!(wm.latent_frames(), 4 / t);
        // A chunk is still `horizon` frames, streamed in order, and batching changes nothing.
        let mut order = Vec::new();
        let alone = wm
            .rollout(vec![spec(&wm, "tabletop_human", 2, 3)], |r, c, f| {
                order.push((r, c, f.len()))
            })
            .unwrap();
        assert_eq!(order, vec![(0, 0, 4), (0, 1, 4)], "{cond}, T = {t}");
        let both = wm
            .rollout(
                vec![
                    spec(&wm, "tabletop_humanoid", 1, 8),
                    spec(&wm, "tabletop_human", 2, 3),
                ],
                |_, _, _| {},
            )
            .unwrap();
        assert_eq!(both[0].len(), 4);
        let diff = max_pixel_diff(&alone[0], &both[1]);
        assert!(
            diff <= 1,
            "{cond}, T = {t}: batching changed frames by {diff}"
        );
        // The actions reach the frames through the grouped condition.
        let mut moved = spec(&wm, "tabletop_human", 2, 3);
        moved.actions.iter_mut().for_each(|a| *a = -*a + 0.5);
        let other = wm.rollout(vec![moved], |_, _, _| {}).unwrap();
        assert_ne!(alone[0], other[0], "{cond}, T = {t}: actions ignored");
    }
    // A horizon that the temporal factor does not divide is refused when the model is built.
    let e = tiny_model_with(CondMode::Unit, 3, &device).err().unwrap();
    assert!(e.to_string().contains("temporal factor 3"), "{e}");
}

#[test]
fn one_state_is_carried_forward_through_the_actions() {
    let device = Device::flex();
    let wm = tiny_model(CondMode::Raw, &device).unwrap();
    let info = wm.info().clone();
    let e = info
        .embodiments
        .iter()
        .find(|e| e.name == "tabletop_human")
        .unwrap();
    assert_eq!(
        e.state_names, e.action_names,
        "tabletop actions are next states"
    );
    let one = spec(&wm, "tabletop_human", 3, 4);
    let (s, a, h) = (e.state_dim, e.action_dim, info.horizon);
    // Chunk k starts where chunk k − 1's last action put the body.
    let mut derived = one.state.clone();
    for c in 1..3 {
        derived.extend_from_slice(&one.actions[(c * h - 1) * a..c * h * a]);
    }
    assert_eq!(derived.len(), 3 * s);
    let reused: Vec<f32> = (0..3).flat_map(|_| one.state.clone()).collect();
    let with = |state: Vec<f32>| {
        let mut sp = one.clone();
        sp.state = state;
        wm.rollout(vec![sp], |_, _, _| {}).unwrap().remove(0)
    };
    let got = with(one.state.clone());
    assert_eq!(got, with(derived));
    assert_ne!(got, with(reused), "the derived states must matter");
}

#[test]
fn a_session_fed_chunk_by_chunk_equals_the_rollout() {
    let device = Device::flex();
    let wm = tiny_model(CondMode::Unit, &device).unwrap();
    let info = wm.info().clone();
    let one = spec(&wm, "tabletop_humanoid", 3, 9);
    let per = info.horizon
        * info
            .embodiments
            .iter()
            .find(|e| e.name == one.embodiment)
            .unwrap()
            .action_dim;
    let want = wm
        .rollout(vec![one.clone()], |_, _, _| {})
        .unwrap()
        .remove(0);
    let mut session = wm
        .open(SessionSpec {
            observation: one.observation.clone(),
            embodiment: one.embodiment.clone(),
            state: one.state.clone(),
            steps: one.steps,
            guidance: one.guidance,
            seed: one.seed,
        })
        .unwrap();
    assert_eq!((session.chunks_total(), session.is_done()), (0, true));
    let mut got = Vec::new();
    // Chunk k is given only after chunk k − 1 was generated, as a policy does.
    for actions in one.actions.chunks_exact(per) {
        wm.extend(&mut session, None, actions).unwrap();
        got.extend(wm.step(&mut [&mut session]).unwrap().remove(0));
    }
    assert_eq!(got, want);
    // A wrong chunk is refused with the field named, and the session is unchanged.
    let e = wm
        .extend(&mut session, None, &one.actions[..per - 1])
        .unwrap_err();
    assert_eq!(field(e), "actions");
    let e = wm
        .extend(&mut session, Some(&[f32::NAN; 1]), &one.actions[..per])
        .unwrap_err();
    assert_eq!(field(e), "state");
    assert_eq!(session.chunks_total(), 3);
    let mut bad = SessionSpec {
        observation: one.observation.clone(),
        embodiment: one.embodiment.clone(),
        state: one.state.clone(),
        steps: None,
        guidance: None,
        seed: 0,
    };
    bad.state.push(0.0);
    assert_eq!(field(wm.open(bad).unwrap_err()), "state");
}

#[test]
fn context_noise_is_seeded_and_changes_the_rollout() {
    let device = Device::flex();
    let mut wm = tiny_model(CondMode::Raw, &device).unwrap();
    let go = |wm: &WorldModel| {
        wm.rollout(vec![spec(wm, "tabletop_human", 2, 5)], |_, _, _| {})
            .unwrap()
            .remove(0)
    };
    let clean = go(&wm);
    wm.config.context_noise = 0.3;
    let noised = go(&wm);
    assert_eq!(noised, go(&wm), "same seed, same frames");
    assert_ne!(clean, noised, "the context level reaches the model");
}

#[test]
fn later_chunks_can_take_the_last_generated_latent_as_context() {
    let device = Device::flex();
    for t in [1, 4] {
        let mut wm = tiny_model_with(CondMode::Raw, t, &device).unwrap();
        let go = |wm: &WorldModel| {
            wm.rollout(vec![spec(wm, "tabletop_human", 2, 5)], |_, _, _| {})
                .unwrap()
                .remove(0)
        };
        let reencoded = go(&wm);
        wm.config.context = ContextSource::Latent;
        let latent = go(&wm);
        assert_eq!(latent, go(&wm), "T = {t}: same seed, same frames");
        // The first chunk starts from the observation either way; the second from another latent.
        assert_eq!(latent[..4], reencoded[..4], "T = {t}");
        assert_ne!(
            latent[4..],
            reencoded[4..],
            "T = {t}: the context source changed nothing"
        );
    }
}

/// A rollout driven by another embodiment's actions may give the DiT the scene's body's state:
/// the scene of the actions' own embodiment and state changes nothing, another state changes the
/// video, batching still does not, and a bad scene is refused with its field named.
#[test]
fn a_cross_embodiment_rollout_reads_the_scene_state() {
    let device = Device::flex();
    let wm = tiny_model(CondMode::Raw, &device).unwrap();
    let humanoid = wm
        .info()
        .embodiments
        .iter()
        .find(|e| e.name == "tabletop_humanoid")
        .unwrap()
        .state_dim;
    let plain = spec(&wm, "tabletop_human", 2, 6);
    let scene = |embodiment: &str, state: Vec<f32>| {
        let mut s = plain.clone();
        s.scene = Some(SceneState {
            embodiment: embodiment.into(),
            state,
        });
        s
    };
    let run = |specs: Vec<RolloutSpec>| wm.rollout(specs, |_, _, _| {}).unwrap();
    // Per-chunk scene states equal to the ones the rollout derives: the same video.
    let a = wm
        .info()
        .embodiments
        .iter()
        .find(|e| e.name == "tabletop_human")
        .unwrap()
        .action_dim;
    let h = wm.info().horizon;
    let derived = [
        plain.state.clone(),
        plain.actions[(h - 1) * a..h * a].to_vec(),
    ]
    .concat();
    let own = scene("tabletop_human", derived);
    assert_eq!(run(vec![plain.clone()]), run(vec![own]));
    let cross = scene("tabletop_humanoid", vec![0.3; humanoid]);
    let alone = run(vec![cross.clone()]).remove(0);
    assert_ne!(
        alone,
        run(vec![plain.clone()]).remove(0),
        "the scene state must matter"
    );
    let batched = run(vec![plain.clone(), cross.clone()]);
    assert_eq!(batched[0], run(vec![plain.clone()]).remove(0));
    assert_eq!(batched[1], alone);
    for (want, bad) in [
        ("scene.embodiment", scene("octopus", vec![0.0; humanoid])),
        (
            "scene.state",
            scene("tabletop_humanoid", vec![0.0; humanoid + 1]),
        ),
        (
            "scene.state",
            scene("tabletop_humanoid", vec![f32::NAN; humanoid]),
        ),
    ] {
        let e = wm.start(bad).unwrap_err();
        let msg = e.to_string();
        assert_eq!(field(e), want, "{msg}");
    }
}

/// A chunk regenerated from its truth: at τ₀ = 1 it is the truth, from any earlier time a
/// deterministic sample that moves further from the truth the earlier it starts; batch sizes
/// that do not match are refused.
#[test]
fn chunks_regenerate_from_their_truth() {
    use burn::tensor::{Distribution, Tensor};
    use wmunit_model::wm::ChunkBatch;
    let device = Device::flex();
    let wm = tiny_model(CondMode::Raw, &device).unwrap();
    let info = wm.info().clone();
    let (c, h, w) = wm.latent_shape();
    let l = wm.latent_frames();
    let norm = wm.normalizer("tabletop_human").unwrap();
    let one = spec(&wm, "tabletop_human", 1, 3);
    let (state, actions) = wm.unify(norm, &one.state, &one.actions).unwrap();
    let mut chunks = ChunkBatch::new(info.horizon, wm.autoencoder.temporal_factor());
    chunks.push(&actions, &state, norm.embodiment_id);
    chunks.push(&actions, &state, norm.embodiment_id);
    let latents = Tensor::<5>::random([2, 1 + l, c, h, w], Distribution::Normal(0.0, 1.0), &device);
    let noise = Tensor::<5>::random([2, l, c, h, w], Distribution::Normal(0.0, 1.0), &device);
    let truth = latents.clone().narrow(1, 1, l);
    let at = |tau0: f64| {
        wm.regenerate_chunks(latents.clone(), &chunks, tau0, noise.clone())
            .unwrap()
    };
    let dist = |x: Tensor<5>| f64::from((x - truth.clone()).abs().mean().into_scalar::<f32>());
    assert_eq!(at(1.0).into_data(), truth.clone().into_data());
    assert_eq!(at(0.5).into_data(), at(0.5).into_data(), "deterministic");
    let (late, early) = (dist(at(0.95)), dist(at(0.0)));
    assert!(
        late > 0.0 && late < early,
        "from 0.95: {late}, from 0: {early}"
    );
    let mut short = ChunkBatch::new(info.horizon, wm.autoencoder.temporal_factor());
    short.push(&actions, &state, norm.embodiment_id);
    assert!(
        wm.regenerate_chunks(latents.clone(), &short, 0.5, noise.clone())
            .is_err()
    );
    let e = wm
        .regenerate_chunks(latents, &chunks, 1.5, noise)
        .unwrap_err();
    assert_eq!(field(e), "tau0");
}

/// Guidance until a time: 1 (the default) guides every step; a time between gives a third
/// video, neither the guided one nor the conditional field's; a rollout without guidance is
/// unchanged by it.
#[test]
fn guidance_can_stop_at_a_time() {
    let device = Device::flex();
    let mut wm = tiny_model(CondMode::Raw, &device).unwrap();
    wm.config.sampler.steps = 4;
    let mut guided = spec(&wm, "tabletop_human", 1, 2);
    guided.guidance = Some(3.0);
    let mut plain = guided.clone();
    plain.guidance = Some(1.0);
    let run = |wm: &WorldModel, s: &RolloutSpec| wm.rollout(vec![s.clone()], |_, _, _| {}).unwrap();
    let always = run(&wm, &guided);
    let conditional = run(&wm, &plain);
    assert_ne!(always, conditional);
    wm.config.guidance_until = 0.5;
    let half = run(&wm, &guided);
    assert_ne!(
        half, always,
        "the steps from τ 0.5 on are the conditional field's"
    );
    assert_ne!(half, conditional, "the steps before τ 0.5 are guided");
    assert_eq!(run(&wm, &plain), conditional);
    wm.config.guidance_until = 1.0;
    assert_eq!(run(&wm, &guided), always);
}
