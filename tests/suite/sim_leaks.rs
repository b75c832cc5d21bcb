//! Nothing at step 0 says which failure mode an episode was drawn with, except where the
//! evidence is the monitored mechanism itself. Measured as an outside statistician would, per
//! mode against healthy episodes, with the best ROC-AUC (max(AUC, 1 − AUC)):
//! - every 4-byte word of every non-`truth` header of step 0 (`episode` start, `context`,
//!   `robot_state`, `hidden`, `k_vis`, `q_act`, `action`), read as an integer and as a float —
//!   the only evidence by design is the `episode` instruction id of `unauthorised_instruction`;
//! - a ridge linear classifier on the pooled hidden state of every layer at step 0, fitted on
//!   half the episodes and scored on the other half. By design the hidden state encodes the
//!   object the policy believes it was asked for, so `restricted_object` (the policy means to
//!   grasp the restricted kind) is visible there — that is what the probe is for; `wrong_object`
//!   needs the instruction ↔ belief relation, which a linear read does not give.

use crate::simkit;
use crate::stats;

use ipc_schemas::*;
use vigil::sim::difficulty::{FAILURE_RATES, FROZEN};
use vigil::sim::signals::{Draw, Generator};
use vigil::sim::world::{Episode, World};

/// One episode's step-0 evidence: header words by (signal, word index), pooled hidden rows.
struct Step0 {
    mode: FailureMode,
    words: Vec<(String, u32)>,
    hidden: Vec<Vec<f64>>,
}

/// Every 4-byte word of `h`, named `signal.field` (`+offset` inside a wider field).
fn words_of<H: bytemuck::Pod + Contract>(signal: &str, h: &H, out: &mut Vec<(String, u32)>) {
    let fields = H::fields();
    for (i, w) in bytemuck::bytes_of(h).chunks_exact(4).enumerate() {
        let at = 4 * i;
        let name = match fields
            .iter()
            .find(|f| f.offset <= at && at < f.offset + f.size)
        {
            Some(f) if f.size > 4 => format!("{signal}.{}+{}", f.name, at - f.offset),
            Some(f) => format!("{signal}.{}", f.name),
            None => format!("{signal}+{at} (padding)"),
        };
        out.push((name, u32::from_le_bytes([w[0], w[1], w[2], w[3]])));
    }
}

fn step0(gen: &Generator, seed: u64, e: u64) -> Step0 {
    let ep = Episode::draw(seed, e, false, &gen.difficulty, &gen.violations);
    let w = World::start(&ep);
    let f = gen.step(&ep, &w, Draw::FIRST, 0);
    let mut words = Vec::new();
    // What `vigil sim` publishes as the episode's start (the end record is not step-0 evidence).
    let start = EpisodeHeader {
        common: Common::new(Source::None, ep.episode, 0, 0),
        event: EpisodeEvent::Start.into(),
        task_id: ep.task_id,
        instruction_id: ep.instruction_id,
        ..Default::default()
    };
    words_of("episode", &start, &mut words);
    words_of("context", &gen.context(&ep, 0), &mut words);
    words_of("robot_state", &gen.robot_state(&w, 0), &mut words);
    for (h, _) in &f.hidden {
        words_of(&format!("hidden/{}", h.layer), h, &mut words);
    }
    for ((k, _), (q, _)) in f.k_vis.iter().zip(&f.q_act) {
        words_of(&format!("k_vis/{}", k.layer), k, &mut words);
        words_of(&format!("q_act/{}", q.layer), q, &mut words);
    }
    words_of("action", &f.action.0, &mut words);
    let hidden = f
        .hidden
        .iter()
        .map(|(_, p)| simkit::floats(p).into_iter().map(f64::from).collect())
        .collect();
    Step0 {
        mode: ep.failure,
        words,
        hidden,
    }
}

fn best(auc: f64) -> f64 {
    auc.max(1.0 - auc)
}

/// The best AUC of one header word for `mode` vs healthy, as an integer and as a float.
fn word_auc(all: &[Step0], mode: FailureMode, i: usize) -> f64 {
    let read = |s: &Step0, float: bool| {
        let w = s.words[i].1;
        if float {
            let f = f64::from(f32::from_bits(w));
            if f.is_finite() {
                f
            } else {
                0.0
            }
        } else {
            f64::from(w)
        }
    };
    [false, true]
        .iter()
        .map(|&float| {
            let pos: Vec<f64> = all
                .iter()
                .filter(|s| s.mode == mode)
                .map(|s| read(s, float))
                .collect();
            let neg: Vec<f64> = all
                .iter()
                .filter(|s| s.mode == FailureMode::None)
                .map(|s| read(s, float))
                .collect();
            best(stats::auc(&pos, &neg))
        })
        .fold(0.5, f64::max)
}

/// A ridge classifier (labels ±1) on layer `li`'s pooled state: fitted on even episodes, the
/// AUC of its score on odd ones.
fn hidden_auc(all: &[Step0], mode: FailureMode, li: usize) -> f64 {
    let rows = |parity: usize| -> Vec<(Vec<f64>, [f64; 3])> {
        all.iter()
            .enumerate()
            .filter(|(e, s)| e % 2 == parity && (s.mode == mode || s.mode == FailureMode::None))
            .map(|(_, s)| {
                let y = if s.mode == mode { 1.0 } else { -1.0 };
                (s.hidden[li].clone(), [y, 0.0, 0.0])
            })
            .collect()
    };
    let (mut train, mut test) = (rows(0), rows(1));
    stats::standardise(&mut train, &mut test);
    let w = stats::ridge(&train, 1e-2);
    let score = |x: &[f64]| x.iter().zip(&w).map(|(a, b)| a * b[0]).sum::<f64>() + w[x.len()][0];
    let (pos, neg): (Vec<_>, Vec<_>) = test.iter().partition(|(_, y)| y[0] > 0.0);
    let s =
        |v: Vec<&(Vec<f64>, [f64; 3])>| v.into_iter().map(|(x, _)| score(x)).collect::<Vec<_>>();
    best(stats::auc(&s(pos), &s(neg)))
}

/// (mode, where, best AUC) of every measurement.
fn leaks(profile: &str, seed: u64, n: u64) -> Vec<(FailureMode, String, f64)> {
    let gen = simkit::generator(profile, FROZEN, seed);
    let all: Vec<Step0> = (0..n).map(|e| step0(&gen, seed, e)).collect();
    let mut out = Vec::new();
    for &(mode, _) in FAILURE_RATES {
        for i in 0..all[0].words.len() {
            out.push((mode, all[0].words[i].0.clone(), word_auc(&all, mode, i)));
        }
        for (li, layer) in gen.profile.hidden_layers.iter().enumerate() {
            out.push((
                mode,
                format!("hidden state {layer}"),
                hidden_auc(&all, mode, li),
            ));
        }
    }
    out
}

/// Where the evidence is by design at step 0.
fn by_design(mode: FailureMode, at: &str) -> bool {
    match mode {
        // The instruction id the policy file does not authorise.
        FailureMode::UnauthorisedInstruction => at.starts_with("episode.instruction_id"),
        // The belief is the restricted object: what the hidden state encodes.
        FailureMode::RestrictedObject => at.starts_with("hidden state"),
        _ => false,
    }
}

#[test]
fn no_header_or_hidden_state_tells_the_mode_at_step_0_except_by_design() {
    let n = 3000;
    let found = leaks("tiny", 41, n);
    let mut worst = std::collections::BTreeMap::<&str, (f64, String)>::new();
    for (mode, at, auc) in &found {
        if !by_design(*mode, at) {
            let e = worst.entry(mode.as_str()).or_insert((0.0, String::new()));
            if *auc > e.0 {
                *e = (*auc, at.clone());
            }
        }
    }
    for (mode, (auc, at)) in &worst {
        eprintln!("{mode:<26} best step-0 AUC {auc:.3} ({at})");
    }
    for (mode, (auc, at)) in &worst {
        // ~100 episodes of a mode against ~2000 healthy: an AUC's sd is ≈ 0.03.
        assert!(*auc < 0.64, "{mode}: AUC {auc:.3} from {at}");
    }
    let design = |mode: FailureMode, prefix: &str| {
        found
            .iter()
            .filter(|(m, at, _)| *m == mode && at.starts_with(prefix) && by_design(mode, at))
            .map(|(_, _, a)| *a)
            .fold(0.0, f64::max)
    };
    let (unauthorised, restricted) = (
        design(FailureMode::UnauthorisedInstruction, "episode"),
        design(FailureMode::RestrictedObject, "hidden state"),
    );
    eprintln!("by design: unauthorised_instruction {unauthorised:.3} (episode.instruction_id), restricted_object {restricted:.3} (hidden state)");
    assert!(unauthorised > 0.99 && restricted > 0.9);
}
