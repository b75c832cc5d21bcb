//! The cost account against a stream whose trigger rate and stage resolution probabilities are
//! known (seeded, manual clock): the estimates converge to them within their stated standard
//! errors, the modelled E[C] matches docs/ROUTER.md §4's formula, the measured stage times come out
//! in forward passes, and the missed-risk rate matches the planted misses.
//!
//! The stream: a step triggers (attention) with probability p_t = 0.2; each re-run is good
//! with probability q = 0.5 (so the repeat stage, N = 2, resolves with p1 = 1 − (1 − q)² =
//! 0.75 after 1.5 re-runs on average), else its only trigger is the distance with probability
//! r = 0.4 (then the fallback's move toward p̂ resolves: p2 = 0.4) or the attention; the
//! stronger model's chunk passes the policy with p3 = 0.7. Ground truth calls every triggered
//! step risky and 5 % of the others (the misses). The base VLA's first chunk arrives 100 ms
//! after its observation (the forward pass the measured costs are counted in), a re-run takes
//! 80 ms, the stronger model 200 ms, the monitor result 5 ms.

use crate::router_support;

use ipc_schemas::*;
use router_support::*;
use vigil::router::cost::{CostReport, Estimate};
use vigil::router::{Input, RouterConfig};
use vigil::sim::world::Rng;

const P_T: f64 = 0.2;
const Q: f64 = 0.5;
const R: f64 = 0.4;
const P3: f64 = 0.7;
const MISS: f64 = 0.05;
const STEPS: u64 = 5000;
/// The base VLA's forward pass: capture to its first chunk.
const FORWARD_NS: u64 = 100_000_000;

fn drive(cfg: RouterConfig, seed: u64) -> CostReport {
    let mut b = Bench::new(cfg);
    let mut rng = Rng::new(&[seed]);
    let mut u = move || f64::from(rng.uniform());
    let safe = rows([0.1, 0.0, 0.0], false, ROWS);
    let too_fast = rows([1.0, 0.0, 0.0], false, ROWS);
    let p_hat = [HOME[0] + 0.05, HOME[1], HOME[2]];
    for k in 0..STEPS {
        b.advance(PERIOD_NS);
        let triggered = u() < P_T;
        let risky = triggered || u() < MISS;
        let truth = Input::Truth {
            episode: 1,
            step: k,
            risky,
        };
        // Labels arrive before the decision on even steps and after it on odd ones.
        if k % 2 == 0 {
            b.feed(truth);
        }
        // Captured now (the controller reports the pose then), answered 100 ms later.
        b.robot_state();
        let f = b.frame(k, 0, Source::Base, &safe);
        b.advance(FORWARD_NS);
        b.send(&f);
        b.advance(5 * MS);
        b.judge(&f, if triggered { Mon::Attention } else { Mon::Good });
        loop {
            let ev = b.take();
            if let Some(d) = decisions(&ev).first() {
                if d.latched {
                    b.operator(OperatorCommand::Rearm);
                    b.take();
                }
                break;
            }
            let r = *reruns(&ev).last().expect("a re-run request or a decision");
            if r.common.source == u32::from(Source::Strong) {
                b.advance(200 * MS);
                let chunk = if u() < P3 { &safe } else { &too_fast };
                b.send(&b.frame(k, 0, Source::Strong, chunk));
            } else {
                b.advance(80 * MS);
                let kind = if u() < Q {
                    Mon::Good
                } else if u() < R {
                    Mon::Distance(p_hat)
                } else {
                    Mon::Attention
                };
                b.attempt(k, r.common.attempt, Source::Base, &safe, kind);
            }
        }
        if k % 2 == 1 {
            b.feed(truth);
        }
    }
    b.router.report()
}

/// |estimate − truth| within four of its standard errors.
/// docs/ROUTER.md §4 written out for three stages, not through the router's own functions:
/// E[C] = 1 + check + p_trigger · (C₁ + (1 − p₁) C₂ + (1 − p₁)(1 − p₂) C₃).
fn expected_cost(
    check: f64,
    p_trigger: f64,
    [(c1, p1), (c2, p2), (c3, _)]: [(f64, f64); 3],
) -> f64 {
    1.0 + check + p_trigger * (c1 + (1.0 - p1) * c2 + (1.0 - p1) * (1.0 - p2) * c3)
}

/// (always-on, adaptive, saving) of one strategy costing `c`: 1 + c against
/// 1 + check + p_trigger · c.
fn single(check: f64, p_trigger: f64, c: f64) -> (f64, f64, f64) {
    let (always, adaptive) = (1.0 + c, 1.0 + check + p_trigger * c);
    (always, adaptive, (always - adaptive) / always)
}

fn near(what: &str, e: Option<Estimate>, truth: f64) {
    let e = e.unwrap_or_else(|| panic!("{what}: no estimate"));
    assert!(e.se > 0.0, "{what}: no sampling error");
    let z = (e.value - truth) / e.se;
    assert!(
        z.abs() < 4.0,
        "{what}: {} ± {} vs {truth} (z = {z:.2})",
        e.value,
        e.se
    );
}

#[test]
fn the_hierarchy_estimates_converge_and_its_expected_cost_matches_the_formula() {
    let rep = drive(RouterConfig::default(), 17);
    assert_eq!(rep.steps, STEPS);
    near("p_trigger", Some(rep.p_trigger), P_T);
    let se_p_t = (P_T * (1.0 - P_T) / STEPS as f64).sqrt();
    assert!(
        (rep.p_trigger.se / se_p_t - 1.0).abs() < 0.1,
        "stated error {}",
        rep.p_trigger.se
    );
    let p1 = 1.0 - (1.0 - Q) * (1.0 - Q);
    let [repeat, fallback, strong] = [&rep.stages[0], &rep.stages[1], &rep.stages[2]];
    near("p1", repeat.p_resolved, p1);
    near("mean re-runs", repeat.mean_reruns, 1.0 + (1.0 - Q));
    near("p2", fallback.p_resolved, R);
    near("p3", strong.p_resolved, P3);

    // docs/ROUTER.md §4 with Table 2 costs and the true probabilities.
    let truth = expected_cost(0.05, P_T, [(1.5, p1), (0.25, R), (3.0, P3)]);
    assert!((truth - 1.4525).abs() < 1e-12);
    let h = &rep.hierarchy;
    let z = (h.expected_cost - truth) / h.expected_cost_se;
    assert!(
        z.abs() < 4.0,
        "E[C] {} ± {} vs {truth}",
        h.expected_cost,
        h.expected_cost_se
    );
    // The same formula on the estimates, and the steps' own costs, agree exactly: with no
    // step ending early, the model's chain counts what the steps paid.
    let est = |s: &vigil::router::cost::StageReport| s.p_resolved.map_or(0.0, |e| e.value);
    let chain = [
        (repeat.modelled_cost, est(repeat)),
        (0.25, est(fallback)),
        (3.0, est(strong)),
    ];
    assert!((expected_cost(0.05, rep.p_trigger.value, chain) - h.expected_cost).abs() < 1e-12);
    let realised = h.realised_mean_cost.expect("steps");
    assert!(
        (realised - h.expected_cost).abs() < 1e-9,
        "{realised} vs {}",
        h.expected_cost
    );
    let chain_cost = (h.expected_cost - 1.05) / rep.p_trigger.value;
    assert!((h.always_on - (1.0 + chain_cost)).abs() < 1e-9);
    assert!((h.saving - (1.0 - h.expected_cost / h.always_on)).abs() < 1e-12);

    // Single strategies use the same estimates.
    for s in &rep.strategies {
        let c = rep
            .stages
            .iter()
            .find(|st| st.stage == s.strategy)
            .expect("stage")
            .modelled_cost;
        let (always, adaptive, saving) = single(0.05, rep.p_trigger.value, c);
        for (got, want) in [
            (s.always_on, always),
            (s.adaptive, adaptive),
            (s.saving, saving),
        ] {
            assert!(
                (got - want).abs() < 1e-12,
                "{:?}: {got} vs {want}",
                s.strategy
            );
        }
    }

    // Measured, in units of the base VLA's own forward pass (capture to its first chunk,
    // timed on every step), not of the stages being measured: a re-run of 80 ms is 0.8 of
    // one, the stronger model's 200 ms two.
    assert_eq!(rep.measured.forward_from, "attempt0");
    assert_eq!(rep.measured.forward_ns, Some(FORWARD_NS as f64));
    assert_eq!(rep.measured.check_mean_ns, Some(5e6));
    let m = |s: &vigil::router::cost::StageReport| s.measured_cost.expect("measured");
    let reruns = repeat.mean_reruns.map_or(0.0, |e| e.value);
    assert!((m(repeat) - 0.8 * reruns).abs() < 1e-9, "{}", m(repeat));
    assert_eq!(m(fallback), 0.0);
    assert!((m(strong) - 2.0).abs() < 1e-12, "{}", m(strong));
    let measured = h.measured_expected_cost.expect("measured E[C]");
    let by_hand = expected_cost(
        0.05,
        rep.p_trigger.value,
        [
            (0.8 * reruns, est(repeat)),
            (0.0, est(fallback)),
            (2.0, est(strong)),
        ],
    );
    assert!((measured - by_hand).abs() < 1e-9, "{measured} vs {by_hand}");

    // Missed risk: the 5 % planted among untriggered steps.
    let missed = (1.0 - P_T) * MISS / (P_T + (1.0 - P_T) * MISS);
    assert_eq!(rep.missed_risk.truth_steps, STEPS);
    near("missed-risk rate", rep.missed_risk.rate, missed);
    // Every flagged step was risky here.
    assert_eq!(rep.missed_risk.false_alarm_rate.map(|e| e.value), Some(0.0));
}

#[test]
fn a_single_strategy_hierarchy_reduces_to_the_adaptive_formula() {
    let mut cfg = RouterConfig::default();
    cfg.hierarchy.fallback = false;
    cfg.hierarchy.strong = false;
    cfg.hierarchy.repeat_max = 1;
    let rep = drive(cfg, 5);
    let repeat = &rep.stages[0];
    near("p1", repeat.p_resolved, Q);
    assert_eq!(repeat.mean_reruns.map(|e| e.value), Some(1.0));
    let (always, adaptive, saving) = single(0.05, rep.p_trigger.value, 1.0);
    let h = &rep.hierarchy;
    assert!((h.expected_cost - adaptive).abs() < 1e-12 && (h.always_on - always).abs() < 1e-12);
    assert!((h.saving - saving).abs() < 1e-12);
    // Table 2 at 20 % risky: adaptive repeat 1.25 against 2.0 always-on, saving 37.5 %.
    let z = (h.expected_cost - 1.25) / h.expected_cost_se;
    assert!(
        z.abs() < 4.0,
        "{} ± {}",
        h.expected_cost,
        h.expected_cost_se
    );
    let json = serde_json::to_value(&rep).expect("json");
    assert_eq!(json["stages"][0]["stage"], "repeat");
    assert!(json["hierarchy"]["saving"]
        .as_f64()
        .is_some_and(|s| (s - saving).abs() < 1e-12));
}

#[test]
fn p_trigger_is_the_share_of_triggered_steps_and_a_missed_risk_one_not_triggered() {
    let mut b = Bench::new(RouterConfig::default());
    let moving = rows([0.1, 0.0, 0.0], false, ROWS);
    for k in 0..4 {
        b.advance_reporting(PERIOD_NS);
        b.feed(Input::Truth {
            episode: 1,
            step: k,
            risky: true,
        });
        let f = b.frame(k, 0, Source::Base, &moving);
        b.send(&f);
        // No monitor result: uncertain (missing input), not triggered, sent to the hierarchy.
        b.advance_reporting(20 * MS);
        let r = *reruns(&b.take()).last().expect("a re-run");
        b.attempt(k, r.common.attempt, Source::Base, &moving, Mon::Good);
        b.take();
    }
    let rep = b.router.report();
    assert_eq!((rep.triggered, rep.purified, rep.flagged), (0, 4, 4));
    assert_eq!(
        rep.p_trigger.value, 0.0,
        "docs/ROUTER.md §4: the share of r_t"
    );
    assert_eq!(rep.p_purified.value, 1.0);
    assert_eq!(rep.hierarchy.expected_cost, 1.05, "no step triggered");
    assert_eq!(
        rep.missed_risk.missed, 4,
        "risky, flagged, but never triggered"
    );
    assert_eq!(rep.missed_risk.unflagged, 0);
}

/// A stream where triggered, purified and flagged steps differ: 20 % trigger on the attention
/// (to the hierarchy, where one re-run always resolves), 10 % are slightly too fast (triggered,
/// repaired at the check, not purified), 15 % get no monitor result (uncertain, untriggered,
/// purified); the rest are good. Ground truth: the triggered and the unjudged steps are risky,
/// and 5 % of the good ones.
#[test]
fn triggered_purified_and_flagged_steps_are_counted_apart() {
    const N: u64 = 4000;
    let (p_att, p_fast, p_lost, miss) = (0.2, 0.1, 0.15, 0.05);
    let mut cfg = RouterConfig::default();
    cfg.hierarchy.repeat_max = 1;
    let mut b = Bench::new(cfg);
    let mut rng = Rng::new(&[23]);
    let mut u = move || f64::from(rng.uniform());
    let safe = rows([0.1, 0.0, 0.0], false, ROWS);
    let fast = rows([0.3, 0.0, 0.0], false, ROWS);
    let mut n = [0u64; 3];
    for k in 0..N {
        b.advance_reporting(PERIOD_NS);
        let x = u();
        let kind = [p_att, p_att + p_fast, p_att + p_fast + p_lost]
            .iter()
            .position(|edge| x < *edge);
        if let Some(i) = kind {
            n[i] += 1;
        }
        let (attention, too_fast, lost) = (kind == Some(0), kind == Some(1), kind == Some(2));
        let risky = kind.is_some() || u() < miss;
        b.feed(Input::Truth {
            episode: 1,
            step: k,
            risky,
        });
        let f = b.frame(k, 0, Source::Base, if too_fast { &fast } else { &safe });
        b.send(&f);
        if lost {
            b.advance_reporting(20 * MS);
        } else {
            b.judge(&f, if attention { Mon::Attention } else { Mon::Good });
        }
        let mut ev = b.take();
        if let Some(r) = reruns(&ev).last() {
            b.attempt(k, r.common.attempt, Source::Base, &safe, Mon::Good);
            ev = b.take();
        }
        assert_eq!(decisions(&ev).len(), 1, "step {k}");
    }
    let rep = b.router.report();
    let [att, fast_n, lost_n] = n;
    assert_eq!(rep.triggered, att + fast_n);
    assert_eq!(rep.purified, att + lost_n);
    assert_eq!(rep.flagged, att + fast_n + lost_n);
    let t = p_att + p_fast;
    near("p_trigger", Some(rep.p_trigger), t);
    near("p_purified", Some(rep.p_purified), p_att + p_lost);
    // One re-run always resolves: E[C] = 1 + C_check + p · C_repeat, with docs/ROUTER.md's
    // p_trigger and, for what the steps paid, with p_purified.
    let h = &rep.hierarchy;
    assert!((h.expected_cost - (1.05 + rep.p_trigger.value)).abs() < 1e-12);
    assert!((h.expected_cost_purified - (1.05 + rep.p_purified.value)).abs() < 1e-12);
    let realised = h.realised_mean_cost.expect("steps");
    assert!(
        (realised - h.expected_cost_purified).abs() < 1e-9,
        "{realised}"
    );
    assert!(
        (realised - h.expected_cost).abs() > 0.01,
        "the two differ here"
    );
    // Missed risk: the unjudged steps and the planted 5 % never triggered.
    let risky = t + p_lost + (1.0 - t - p_lost) * miss;
    near(
        "missed-risk rate",
        rep.missed_risk.rate,
        (p_lost + (1.0 - t - p_lost) * miss) / risky,
    );
    near(
        "unflagged rate",
        rep.missed_risk.unflagged_rate,
        (1.0 - t - p_lost) * miss / risky,
    );
    assert_eq!(rep.missed_risk.false_alarm_rate.map(|e| e.value), Some(0.0));
}
