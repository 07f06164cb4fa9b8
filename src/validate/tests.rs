use super::*;
use crate::action::vocab::fake::FakeVocab;
use crate::action::{ActionContract, CodecRequest, Interval};
use crate::policy::Timings;

fn codec() -> Box<dyn ActionCodec + Send + Sync> {
    let limits = [Interval::new(-0.5, 0.5), Interval::new(-1.5, 1.5)];
    let request = CodecRequest {
        n_bins: 32,
        ..CodecRequest::default()
    };
    ActionContract::build(&FakeVocab::smolvlm_like(), &request, limits, Some(limits))
        .unwrap()
        .codec()
        .unwrap()
}

/// What a codec-exact policy decides for `a`.
fn decision(codec: &dyn ActionCodec, a: Action) -> Decision {
    let tokens = codec.encode(a);
    let (action, refused) = codec.decide(&tokens);
    Decision {
        action,
        tokens,
        refused: refused.map(|r| r.to_string()),
        timings: Timings::default(),
    }
}

fn refusal() -> Decision {
    Decision {
        action: Action::ZERO,
        tokens: vec![1, 2],
        refused: Some("wrong token".into()),
        timings: Timings::default(),
    }
}

fn act(v: f32, w: f32) -> Action {
    Action {
        linear_x: v,
        angular_z: w,
    }
}

fn frame(truth: Action) -> ValFrame {
    ValFrame {
        image: "f.png".into(),
        instruction: "go".into(),
        truth,
    }
}

#[test]
fn identical_policies_agree_exactly() {
    let c = codec();
    let d: Vec<Decision> = (0..10)
        .map(|i| decision(c.as_ref(), act(0.05 * i as f32 - 0.2, 0.1 * i as f32 - 0.5)))
        .collect();
    let dr = drift(("a", &d), ("b", &d), c.as_ref());
    assert_eq!(dr.token_agreement, 1.0);
    for dim in &dr.dims {
        assert_eq!(dim.max_abs, 0.0);
        assert_eq!(dim.bin_histogram[0], 10);
    }
    let v = verdict(
        &dr,
        &quality("a", &d, &[], c.as_ref()),
        &quality("b", &d, &[], c.as_ref()),
        &Thresholds::default(),
    );
    assert!(v.pass, "{:?}", v.failures);
}

#[test]
fn one_bin_shift_is_measured_in_units_and_bins() {
    let c = codec();
    let res = c.contract().resolution();
    let crate::action::CodecSpec::Bins(spec) = &c.contract().codec else {
        panic!("bins")
    };
    for (r, range) in res.iter().zip(&spec.ranges) {
        assert!((r - range.span() / 32.0).abs() < 1e-6);
    }
    let base = act(0.1, 0.3);
    let a: Vec<Decision> = (0..100).map(|_| decision(c.as_ref(), base)).collect();
    let mut b = a.clone();
    // Three frames move one bin in linear_x, one frame moves five bins in angular_z.
    for d in b.iter_mut().take(3) {
        *d = decision(c.as_ref(), act(base.linear_x + res[0], base.angular_z));
    }
    b[3] = decision(
        c.as_ref(),
        act(base.linear_x, base.angular_z + 5.0 * res[1]),
    );
    let dr = drift(("a", &a), ("b", &b), c.as_ref());
    assert!((dr.token_agreement - 0.96).abs() < 1e-9);
    let (lx, az) = (&dr.dims[0], &dr.dims[1]);
    assert_eq!(lx.bin_histogram[..2], [97, 3]);
    assert!((lx.max_bins - 1.0).abs() < 1e-3 && (lx.max_abs - res[0] as f64).abs() < 1e-5);
    assert_eq!(az.bin_histogram[5], 1);
    // p99 of 100 values is the 99th smallest: 3 of them are shifted, so p99 is one bin.
    assert!((lx.p99_bins - 1.0).abs() < 1e-3);
    assert!(az.p99_abs < 1e-9);
    let qa = quality("a", &a, &[], c.as_ref());
    let strict = Thresholds {
        max_disagreement: 0.01,
        ..Thresholds::default()
    };
    let v = verdict(&dr, &qa, &qa, &strict);
    assert!(
        !v.pass && v.failures[0].contains("4.0 % of frames"),
        "{:?}",
        v.failures
    );
    let mut tight = Thresholds::default();
    tight.set_abs_error("linear_x=0.01").unwrap();
    let v = verdict(&dr, &qa, &qa, &tight);
    assert!(
        v.failures.iter().any(|f| f.contains("linear_x p99")),
        "{:?}",
        v.failures
    );
    let worst = worst_frames(&a, &b, &vec![frame(base); 100], c.as_ref(), 2);
    assert_eq!(worst.len(), 2);
    assert!((worst[0].distance_bins - 5.0).abs() < 1e-3);
    assert!(worst[0].copy.starts_with("worst/00_"));
}

#[test]
fn quality_counts_exact_actions_tokens_and_refusals() {
    let c = codec();
    let frames = vec![frame(act(0.2, 0.0)), frame(act(-0.1, 0.6))];
    let decs = vec![decision(c.as_ref(), act(0.2, 0.0)), refusal()];
    let q = quality("p", &decs, &frames, c.as_ref());
    assert_eq!(q.action_accuracy, 0.5);
    assert_eq!(q.token_accuracy, 0.5);
    assert_eq!(q.refusals, 1);
    // The refused frame executes zero: its error is the truth itself.
    assert!(
        (q.mae[0] - 0.05).abs() < 0.02 && (q.mae[1] - 0.3).abs() < 0.05,
        "{:?}",
        q.mae
    );
    // Extra refusals beyond the reference's fail the gate.
    let ok = vec![decision(c.as_ref(), act(0.2, 0.0)); 2];
    let dr = drift(("r", &ok), ("c", &decs), c.as_ref());
    let v = verdict(
        &dr,
        &quality("r", &ok, &frames, c.as_ref()),
        &q,
        &Thresholds::default(),
    );
    assert!(
        v.failures.iter().any(|f| f.contains("refuses 1 frames")),
        "{:?}",
        v.failures
    );
}

#[test]
fn thresholds_reject_unknown_dimensions_and_bad_fractions() {
    let mut t = Thresholds::default();
    assert!(t.set_abs_error("linear_y=0.1").is_err());
    assert!(t.set_abs_error("linear_x").is_err());
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("t.toml");
    std::fs::write(&p, "max_disagreement = 2.0\n").unwrap();
    let e = Thresholds::load(&p).unwrap_err().to_string();
    assert!(
        e.contains("t.toml") && e.contains("max_disagreement"),
        "{e}"
    );
    std::fs::write(&p, "max_disagrement = 0.1\n").unwrap();
    assert!(Thresholds::load(&p).is_err());
    std::fs::write(
        &p,
        "max_disagreement = 0.2\n[max_abs_error]\nangular_z = 0.3\n",
    )
    .unwrap();
    let t = Thresholds::load(&p).unwrap();
    assert_eq!(t.max_disagreement, 0.2);
    // The same table inside a recipe.
    let recipe = dir.path().join("r.toml");
    let body = std::fs::read_to_string(&p)
        .unwrap()
        .replace("[max_abs_error]", "[validate.max_abs_error]");
    std::fs::write(&recipe, format!("base_model = \"x\"\n[validate]\n{body}")).unwrap();
    assert_eq!(Thresholds::load(&recipe).unwrap(), t);
    assert_eq!(t.max_abs_error["angular_z"], 0.3);
    assert_eq!(t.max_abs_error["linear_x"], 0.05);
}
