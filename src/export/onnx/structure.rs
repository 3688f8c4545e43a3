//! How the parts' scores become the action `Policy::act` takes (`src/learn/model.rs`,
//! `src/learn/scores.rs`), and the probabilities `Policy::probabilities` gives:
//!
//! - continuous: the scores rounded to float32 and clipped, max(score, low) then min(·, high);
//!   an ensemble first clips each member in float64 and takes their mean;
//! - discrete and multi-discrete: the argmax of each component's block of scores, the lowest
//!   index on ties; an ensemble takes the argmax of its members' mean softmax;
//! - SMILe's mixture: part j acts when `draw` < w₀ + … + w_j (the first such j, the last part
//!   otherwise), its probabilities are the weighted mean of the parts';
//! - Forward Training: part ⌊t / k⌋ acts at step `t`, the last part beyond.
//!
//! The choice of part is a chain of `Where` nodes over every part's action, so one graph holds
//! a non-stationary or stochastic policy, with `t` or `draw` as an input of its own.

use super::graph::{int, Elem, Graph, Value};
use super::parts::{self, Observation};
use crate::domain::space::ActionSpace;
use crate::learn::model::{Policy, Structure};

/// The graph's results: the action, and for a categorical space the probabilities.
pub struct Outputs {
    pub action: Value,
    pub probabilities: Option<Value>,
}

/// What picks the acting part: the step of each state (Forward Training) or a uniform draw
/// per state (SMILe).
pub enum Chooser<'a> {
    None,
    Step(&'a Value),
    Draw(&'a Value),
}

/// The action and probabilities of `policy` in the states `x`.
pub fn build(g: &mut Graph, policy: &Policy, x: &mut Observation, chooser: Chooser) -> Outputs {
    let mut scores = Vec::with_capacity(policy.parts.len());
    for (j, part) in policy.parts.iter().enumerate() {
        g.scope(&format!("part{j}"));
        scores.push(parts::scores(g, x, part));
    }
    g.scope(match policy.structure {
        Structure::Ensemble => "ensemble",
        Structure::Mixture { .. } => "mixture",
        Structure::PerTimestep { .. } => "per_timestep",
        Structure::Single => "action",
    });
    let space = &policy.action_space;
    let conditions = conditions(g, &policy.structure, chooser, scores.len());
    match space {
        ActionSpace::Continuous { low, high } => {
            let action = match policy.structure {
                Structure::Ensemble => {
                    let members: Vec<Value> =
                        scores.iter().map(|s| clip_f64(g, s, low, high)).collect();
                    let mut sum = members[0].clone();
                    for m in &members[1..] {
                        sum = g.op("Add", &[&sum, m], Vec::new(), Elem::Double);
                    }
                    let count = g.f64s("members", &[], &[members.len() as f64]);
                    let mean = g.op("Div", &[&sum, &count], Vec::new(), Elem::Double);
                    clip_f32(g, &mean, low, high)
                }
                _ => {
                    let actions: Vec<Value> =
                        scores.iter().map(|s| clip_f32(g, s, low, high)).collect();
                    choose(g, &conditions, actions, true)
                }
            };
            Outputs {
                action,
                probabilities: None,
            }
        }
        ActionSpace::Discrete { .. } | ActionSpace::MultiDiscrete { .. } => {
            let blocks = space.blocks().expect("a categorical space has blocks");
            let rank2 = matches!(space, ActionSpace::MultiDiscrete { .. });
            let probabilities: Vec<Value> = scores
                .iter()
                .map(|s| block_softmax(g, s, &blocks))
                .collect();
            let weighted = |g: &mut Graph, weights: &[f64]| {
                let mut total: Option<Value> = None;
                for (p, &w) in probabilities.iter().zip(weights) {
                    let w = g.f64s("weight", &[], &[w]);
                    let term = g.op("Mul", &[p, &w], Vec::new(), Elem::Double);
                    total = Some(match total {
                        None => term,
                        Some(t) => g.op("Add", &[&t, &term], Vec::new(), Elem::Double),
                    });
                }
                total.expect("a policy has at least one part")
            };
            let (action, p) = match &policy.structure {
                Structure::Ensemble => {
                    let w = vec![1.0 / scores.len() as f64; scores.len()];
                    let mean = weighted(g, &w);
                    (block_argmax(g, &mean, &blocks, rank2), mean)
                }
                Structure::Mixture { weights } => {
                    let actions = scores
                        .iter()
                        .map(|s| block_argmax(g, s, &blocks, rank2))
                        .collect();
                    let action = choose(g, &conditions, actions, rank2);
                    (action, weighted(g, weights))
                }
                Structure::Single | Structure::PerTimestep { .. } => {
                    let actions = scores
                        .iter()
                        .map(|s| block_argmax(g, s, &blocks, rank2))
                        .collect();
                    let action = choose(g, &conditions, actions, rank2);
                    (action, choose(g, &conditions, probabilities.clone(), true))
                }
            };
            let p = g.cast(&p, Elem::Float);
            Outputs {
                action,
                probabilities: Some(p),
            }
        }
    }
}

/// For each part but the last, whether it acts (boolean, one per state): `draw` < w₀ + … + w_j
/// for a mixture (the cumulative weights summed in order, as `Policy::acting_part` sums them),
/// `t` < (j + 1)·k per timestep. The last part acts where none of these holds.
fn conditions(g: &mut Graph, structure: &Structure, chooser: Chooser, parts: usize) -> Vec<Value> {
    let last = parts.saturating_sub(1);
    match (structure, chooser) {
        (Structure::Mixture { weights }, Chooser::Draw(draw)) => {
            let mut cumulative = 0.0;
            weights[..last]
                .iter()
                .map(|w| {
                    cumulative += w;
                    let bound = g.f64s("cumulative_weight", &[], &[cumulative]);
                    g.op("Less", &[draw, &bound], Vec::new(), Elem::Bool)
                })
                .collect()
        }
        (Structure::PerTimestep { steps_per_part }, Chooser::Step(t)) => (0..last)
            .map(|j| {
                let end = (j as i64 + 1) * i64::from(*steps_per_part);
                let end = g.i64s("block_end", &[], &[end]);
                g.op("Less", &[t, &end], Vec::new(), Elem::Bool)
            })
            .collect(),
        _ => Vec::new(),
    }
}

/// Where(c₀, a₀, Where(c₁, a₁, … a_last)): the first candidate whose condition holds, the
/// last one otherwise. `rank2`: the candidates are batch × m (a condition per state is made
/// batch × 1 to broadcast).
fn choose(g: &mut Graph, conditions: &[Value], candidates: Vec<Value>, rank2: bool) -> Value {
    let mut candidates = candidates;
    let mut chosen = candidates.pop().expect("a policy has at least one part");
    for (condition, candidate) in conditions.iter().zip(candidates).rev() {
        let condition = if rank2 {
            let axis = g.ints("axis", &[1]);
            g.op("Unsqueeze", &[condition, &axis], Vec::new(), Elem::Bool)
        } else {
            condition.clone()
        };
        chosen = g.op(
            "Where",
            &[&condition, &candidate, &chosen],
            Vec::new(),
            candidate.elem,
        );
    }
    chosen
}

/// `action_from_scores` for a box: (score as f32).max(low).min(high).
fn clip_f32(g: &mut Graph, scores: &Value, low: &[f32], high: &[f32]) -> Value {
    let s = g.cast(scores, Elem::Float);
    let lo = g.f32s("low", &[low.len()], low);
    let hi = g.f32s("high", &[high.len()], high);
    let above = g.op("Max", &[&s, &lo], Vec::new(), Elem::Float);
    g.op("Min", &[&above, &hi], Vec::new(), Elem::Float)
}

/// An ensemble member's action as a number: the score clipped to the bounds in float64.
fn clip_f64(g: &mut Graph, scores: &Value, low: &[f32], high: &[f32]) -> Value {
    let s = g.cast(scores, Elem::Double);
    let low: Vec<f64> = low.iter().map(|&v| f64::from(v)).collect();
    let high: Vec<f64> = high.iter().map(|&v| f64::from(v)).collect();
    let lo = g.f64s("low", &[low.len()], &low);
    let hi = g.f64s("high", &[high.len()], &high);
    let above = g.op("Max", &[&s, &lo], Vec::new(), Elem::Double);
    g.op("Min", &[&above, &hi], Vec::new(), Elem::Double)
}

/// The softmax of each block of scores, side by side, in float64 (`block_softmax`).
fn block_softmax(g: &mut Graph, scores: &Value, blocks: &[usize]) -> Value {
    let s = g.cast(scores, Elem::Double);
    if let [_] = blocks {
        return g.op("Softmax", &[&s], vec![int("axis", 1)], Elem::Double);
    }
    let mut start = 0;
    let mut parts = Vec::with_capacity(blocks.len());
    for &n in blocks {
        let block = g.columns(&s, start, start + n);
        parts.push(g.op("Softmax", &[&block], vec![int("axis", 1)], Elem::Double));
        start += n;
    }
    g.concat(&parts)
}

/// The index of the largest score of each block (the first on ties), int64: one per state for
/// a discrete space, batch × components for a multi-discrete one.
fn block_argmax(g: &mut Graph, scores: &Value, blocks: &[usize], rank2: bool) -> Value {
    if !rank2 {
        return g.op(
            "ArgMax",
            &[scores],
            vec![int("axis", 1), int("keepdims", 0)],
            Elem::Int64,
        );
    }
    let mut start = 0;
    let mut indices = Vec::with_capacity(blocks.len());
    for &n in blocks {
        let block = g.columns(scores, start, start + n);
        indices.push(g.op(
            "ArgMax",
            &[&block],
            vec![int("axis", 1), int("keepdims", 1)],
            Elem::Int64,
        ));
        start += n;
    }
    g.concat(&indices)
}
