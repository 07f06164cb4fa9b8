//! Arbitrary text as `action_contract.json`. A contract that loads must build its codec, survive
//! a JSON round trip, and turn its own encoding of any in-limits command back into a command.
#![no_main]

use libfuzzer_sys::fuzz_target;
use litevla::action::{Action, ActionContract};

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(c) = ActionContract::from_json(text, "fuzz.json") else {
        return;
    };
    let back = ActionContract::from_json(&c.to_json(), "round trip").expect("own JSON loads");
    assert!(c.diff(&back).is_empty(), "{:?}", c.diff(&back));
    let codec = c.codec().expect("a validated contract builds its codec");
    assert!(c.resolution().iter().all(|r| r.is_finite() && *r > 0.0));
    assert!(
        !codec.allowed_next(&[]).is_empty(),
        "the mask allows a first token"
    );
    let [x, z] = [&c.limits[0], &c.limits[1]];
    for (lx, az) in [
        (x.min, z.min),
        (x.max, z.max),
        ((x.min + x.max) / 2.0, (z.min + z.max) / 2.0),
        (x.min, z.max),
    ] {
        let a = Action::from_array([lx, az]);
        let tokens = codec.encode(a);
        let (got, refusal) = codec.decide(&tokens);
        assert_eq!(refusal, None, "{a:?} -> {tokens:?} -> {got:?}");
        assert!((x.min..=x.max).contains(&got.linear_x), "{got:?}");
        assert!((z.min..=z.max).contains(&got.angular_z), "{got:?}");
    }
});
