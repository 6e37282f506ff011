//! Guidance weights, request construction per rewrite rule, and config defaults.

use checkvla_control::guidance::{entry_scale, rtc_soft_mask, suffix_weights};
use checkvla_control::toy::{ScriptedMonitor, ToyEnv, ToyEnvConfig, ToyPolicy};
use checkvla_control::{
    ChannelGroup, ChannelRates, ControlConfig, ControlError, ExecutionMode, LatencyModel, NullSink,
    RequestKind, RewriteRule, RunOptions, Runner, SampleRequest,
};
use checkvla_memory::MemoryConfig;

const G: [ChannelGroup; 2] = [ChannelGroup::Mobility, ChannelGroup::Manipulation];

#[test]
fn the_entry_scale_is_one_at_zero_exceedance_and_decreases_toward_w_min() {
    assert_eq!(entry_scale(0.0, 0.0, 1.38), 1.0);
    let mut prev = 1.0;
    for k in 1..20 {
        let w = entry_scale(k as f32 * 0.5, 0.2, 1.38);
        assert!(w < prev && w > 0.2);
        prev = w;
    }
    assert!((entry_scale(1.0, 0.0, 1.38) - (-1.38f32).exp()).abs() < 1e-6);
    assert_eq!(
        entry_scale(f32::NAN, 0.0, 1.38),
        1.0,
        "bad exceedance is treated as 0"
    );
}

#[test]
fn suffix_weights_decay_per_channel_group_and_vanish_outside_the_reference() {
    let rates = ChannelRates {
        mobility: 0.6,
        manipulation: 0.9,
    };
    let w = suffix_weights(10, &G, 3, 7, 0.5, rates);
    for h in 0..10 {
        let (mob, man) = (w[h * 2], w[h * 2 + 1]);
        if (3..7).contains(&h) {
            let dh = (h - 3) as f32;
            assert!((mob - 0.5 * (-0.6 * dh).exp()).abs() < 1e-6);
            assert!((man - 0.5 * (-0.9 * dh).exp()).abs() < 1e-6);
        } else {
            assert_eq!((mob, man), (0.0, 0.0), "h = {h}");
        }
    }
}

#[test]
fn the_rtc_mask_freezes_the_prefix_and_decays_to_zero_at_the_overlap_end() {
    let w = rtc_soft_mask(10, 1, 3, 8);
    assert_eq!(w[..3], [1.0, 1.0, 1.0]);
    assert!(w[3..8].windows(2).all(|p| p[1] < p[0]));
    assert!(w[3] < 1.0 && w[7] > 0.0);
    assert_eq!(w[8..], [0.0, 0.0]);
}

fn rewrite_request(rule: RewriteRule, exceedance: f32) -> SampleRequest {
    let mut env = ToyEnv::new(ToyEnvConfig {
        success_enabled: false,
        ..ToyEnvConfig::default()
    });
    let mut policy = ToyPolicy::new(1);
    let mut monitor = ScriptedMonitor::new([20], exceedance);
    let cfg = ControlConfig {
        rewrite_rule: rule,
        ..ControlConfig::default()
    };
    let mem = MemoryConfig {
        tokens_per_keyframe: 1,
        ..MemoryConfig::default()
    };
    let mut sink = NullSink;
    let opts = RunOptions {
        seed: 1,
        mode: ExecutionMode::CheckVla,
        max_ticks: 30,
        trace: false,
        capture_first_trigger: false,
    };
    Runner::new(&mut env, &mut policy, &mut monitor, &mut sink, cfg, mem)
        .unwrap()
        .run(&opts)
        .unwrap();
    policy
        .requests
        .iter()
        .find(|r| matches!(r.kind, RequestKind::Rewrite { .. }))
        .unwrap()
        .clone()
}

#[test]
fn a_guided_rewrite_references_the_old_chunk_from_the_trigger_and_clamps_d_lat_positions() {
    let req = rewrite_request(RewriteRule::GuidedSuffix, 1.0);
    assert_eq!(
        req.kind,
        RequestKind::Rewrite {
            rule: RewriteRule::GuidedSuffix
        }
    );
    assert_eq!((req.tick, req.reference_len, req.prefix_len), (20, 30, 3));
    assert_eq!(req.reference.len(), 30 * 4);
    assert_eq!(req.exceedance, 1.0);
    let w0 = (-1.38f32).exp();
    assert!(
        (req.weights[3 * 4] - w0).abs() < 1e-6,
        "mobility entry weight is w0(e)"
    );
    assert!(
        (req.weights[3 * 4 + 2] - w0).abs() < 1e-6,
        "manipulation entry weight is w0(e)"
    );
    assert!(
        req.weights[30 * 4..].iter().all(|&w| w == 0.0),
        "zero beyond the reference"
    );
    assert!(
        req.weights[..3 * 4].iter().all(|&w| w == 0.0),
        "prefix is clamped, not mixed"
    );
}

#[test]
fn each_rewrite_rule_builds_its_documented_request() {
    let hard = rewrite_request(RewriteRule::HardPrefixFullRewrite, 1.0);
    assert_eq!(hard.prefix_len, 3);
    assert!(hard.weights.iter().all(|&w| w == 0.0));
    let free = rewrite_request(RewriteRule::Unconstrained, 1.0);
    assert_eq!(free.prefix_len, 0);
    assert!(free.weights.iter().all(|&w| w == 0.0));
    let fixed = rewrite_request(RewriteRule::FixedW { w0: 0.5 }, 9.0);
    assert!(
        (fixed.weights[3 * 4] - 0.5).abs() < 1e-6,
        "fixed w0 ignores e"
    );
    let rtc = rewrite_request(RewriteRule::RtcInpainting, 1.0);
    assert_eq!(rtc.weights[0], 1.0);
    assert_eq!(rtc.prefix_len, 3);
}

#[test]
fn the_default_config_is_the_papers() {
    let c = ControlConfig::default();
    assert_eq!(
        (c.chunk_len, c.flow_steps, c.d_lat_ticks, c.s_min_ticks),
        (50, 10, 3, 8)
    );
    assert_eq!(c.periodic_interval_ticks, 39);
    assert_eq!(
        (c.lambda_replan.mobility, c.lambda_replan.manipulation),
        (0.60, 0.90)
    );
    assert_eq!(
        (c.lambda_regular.mobility, c.lambda_regular.manipulation),
        (0.10, 0.15)
    );
    assert_eq!((c.w_min, c.beta), (0.0, 1.38));
    assert_eq!(c.rewrite_rule, RewriteRule::GuidedSuffix);
    assert_eq!(c.latency, LatencyModel::Scheduled);
}

#[test]
fn the_config_round_trips_and_rejects_unknown_fields_and_bad_values() {
    let c = ControlConfig::default();
    let json = serde_json::to_string(&c).unwrap();
    assert_eq!(serde_json::from_str::<ControlConfig>(&json).unwrap(), c);
    assert!(serde_json::from_str::<ControlConfig>(r#"{"d_lat": 3}"#).is_err());
    let over: ControlConfig = serde_json::from_str(
        r#"{"latency": {"kind": "overrun", "probability": 0.1, "max_extra_ticks": 2}}"#,
    )
    .unwrap();
    assert!(matches!(over.latency, LatencyModel::Overrun { .. }));
    let bad = ControlConfig {
        d_lat_ticks: 50,
        ..ControlConfig::default()
    };
    assert!(matches!(
        bad.validate(),
        Err(ControlError::InvalidConfig {
            field: "d_lat_ticks",
            ..
        })
    ));
}
