//! One training step and what it is made of: the batch's forward and backward split over
//! threads (`batch_grads`), SEP's routing of the batch and the slots it opens, the learning-rate
//! schedule, the log line of an iteration. The stage loop that calls it (start or resume, prepare
//! a stage, train it, evaluate it, write results) is `experiment`.

use super::data::{to_batch, SkillData};
use super::lamb::Lamb;
use crate::config::setting::{Routing, Schedule};
use crate::lang::TextEncoder;
use crate::model::perceiver::{q_loss, Group};
use crate::model::policy::Policy;
use crate::model::sep::Codes;
use crate::strategy::{LossInput, Strategy};
use anyhow::Result;
use std::path::Path;

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
/// What one trained stage reports.
pub struct StageSummary {
    pub stage: usize,
    pub skills: Vec<String>,
    pub iterations: u64,
    pub trainable_params: usize,
    pub total_params: usize,
    pub seconds: f64,
    pub final_loss: f64,
}

/// One line of `train_log.jsonl`.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct LogLine {
    pub stage: usize,
    pub iter: u64,
    pub loss: f64,
    pub trans: f64,
    pub rot: f64,
    pub grip: f64,
    pub coll: f64,
    /// The strategy's extra loss (SRD for NBAgent), already weighted.
    pub extra: f64,
    /// SSR's loss (absent from the line without SSR).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub ssr: f64,
    /// Of which the semantic term, weighted (`lambda1 L_S`; absent without a teacher).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub ssr_sem: f64,
    pub lr: f64,
    pub grad_norm: f64,
    pub it_s: f64,
}

impl LogLine {
    /// The line after iteration `iter` of stage `stage`.
    pub fn of(stage: usize, iter: u64, p: LossTerms, lr: f64, grad_norm: f64, it_s: f64) -> LogLine {
        let LossTerms { trans, rot, grip, coll, extra, ssr, ssr_sem } = p;
        LogLine { stage, iter, loss: p.total(), trans, rot, grip, coll, extra, ssr, ssr_sem, lr, grad_norm, it_s }
    }
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

/// The batch's mean loss by term: PerAct's four Q-function cross-entropies and the strategy's
/// extra term (SRD for NBAgent, LwF's distillation; already weighted).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct LossTerms {
    pub trans: f64,
    pub rot: f64,
    pub grip: f64,
    pub coll: f64,
    pub extra: f64,
    /// SSR's rendering loss (`L_C + lambda1 L_S`).
    pub ssr: f64,
    /// Its semantic part `lambda1 L_S`, already inside `ssr` (not summed again).
    pub ssr_sem: f64,
}

impl LossTerms {
    fn as_array(&self) -> [f64; 6] {
        [self.trans, self.rot, self.grip, self.coll, self.extra, self.ssr]
    }

    /// The loss the optimiser minimised: the terms summed in their order.
    pub fn total(&self) -> f64 {
        self.as_array().iter().sum()
    }

    /// Every field in declaration order (what data-parallel ranks sum, `dist`).
    pub fn to_array(&self) -> [f64; 7] {
        [self.trans, self.rot, self.grip, self.coll, self.extra, self.ssr, self.ssr_sem]
    }

    /// The inverse of [`LossTerms::to_array`] (missing values read as zero).
    pub fn from_array(v: &[f64]) -> LossTerms {
        let at = |i: usize| v.get(i).copied().unwrap_or(0.0);
        LossTerms { trans: at(0), rot: at(1), grip: at(2), coll: at(3), extra: at(4), ssr: at(5), ssr_sem: at(6) }
    }

    fn add(&mut self, o: &LossTerms) {
        self.trans += o.trans;
        self.rot += o.rot;
        self.grip += o.grip;
        self.coll += o.coll;
        self.extra += o.extra;
        self.ssr += o.ssr;
        self.ssr_sem += o.ssr_sem;
    }
}

/// Gradients in `opt.params` order (`None` for a frozen variable) and the loss terms.
pub type BatchGrads = (Vec<Option<candle_core::Tensor>>, LossTerms);

/// Forward and backward of one batch split over `workers` threads (data parallel, each on
/// single-threaded candle ops). Each part's loss is weighted by its share of the batch, so the
/// summed gradients are those of the whole batch's mean loss. Parts are summed in a fixed order:
/// the same thread count gives the same bits. `stage` is the stage being trained (0-based).
#[allow(clippy::too_many_arguments)]
pub fn batch_grads(
    policy: &Policy,
    opt: &Lamb,
    samples: Vec<super::data::Sample>,
    codes: Option<&[usize]>,
    workers: usize,
    strategy: &dyn Strategy,
    teacher: Option<&Policy>,
    stage: usize,
) -> Result<BatchGrads> {
    let b = samples.len();
    let memory_in_batch = samples.iter().filter(|s| s.memory).count();
    let w = workers.clamp(1, b.max(1));
    // contiguous chunks, sizes differing by at most one
    let mut chunks: Vec<Part> = Vec::with_capacity(w);
    let mut it = samples.into_iter();
    let mut start = 0;
    for k in 0..w {
        let n = b / w + usize::from(k < b % w);
        let samples: Vec<_> = it.by_ref().take(n).collect();
        chunks.push(Part { samples, codes: codes.map(|c| c[start..start + n].to_vec()) });
        start += n;
    }
    let ctx = PartCtx { policy, opt, strategy, teacher, batch: b, memory_in_batch, stage };
    let results: Vec<Result<BatchGrads>> = if w == 1 {
        chunks.into_iter().map(|c| part_grads(&ctx, c)).collect()
    } else {
        std::thread::scope(|s| {
            let hs: Vec<_> = chunks.into_iter().map(|c| s.spawn(|| part_grads(&ctx, c))).collect();
            hs.into_iter()
                .map(|h| h.join().unwrap_or_else(|_| Err(anyhow::anyhow!("a training worker panicked"))))
                .collect()
        })
    };
    let mut total: Option<BatchGrads> = None;
    for r in results {
        let (g, p) = r?;
        total = Some(match total {
            None => (g, p),
            Some((mut acc, mut ap)) => {
                for (a, x) in acc.iter_mut().zip(g) {
                    *a = match (a.take(), x) {
                        (Some(a), Some(x)) => Some((a + x)?),
                        (a, x) => a.or(x),
                    };
                }
                ap.add(&p);
                (acc, ap)
            }
        });
    }
    total.ok_or_else(|| anyhow::anyhow!("an empty batch"))
}

/// [`batch_grads`] on a data-parallel rank (`dist`): this rank's contiguous share of the batch
/// (each sample weighted by its share of the whole batch, as a worker thread's part), its
/// gradients summed over the ranks. One process is `batch_grads` itself.
#[allow(clippy::too_many_arguments)]
pub fn batch_grads_ranked(
    policy: &Policy,
    opt: &Lamb,
    samples: Vec<super::data::Sample>,
    codes: Option<&[usize]>,
    workers: usize,
    strategy: &dyn Strategy,
    teacher: Option<&Policy>,
    stage: usize,
    ranks: &super::dist::Ranks,
) -> Result<BatchGrads> {
    if ranks.is_single() {
        return batch_grads(policy, opt, samples, codes, workers, strategy, teacher, stage);
    }
    let b = samples.len();
    let memory_in_batch = samples.iter().filter(|s| s.memory).count();
    let (start, len) = ranks.share(b);
    let mine: Vec<_> = samples.into_iter().skip(start).take(len).collect();
    let part = Part { samples: mine, codes: codes.map(|c| c[start..start + len].to_vec()) };
    let ctx = PartCtx { policy, opt, strategy, teacher, batch: b, memory_in_batch, stage };
    let local = if len == 0 { (vec![None; opt.params.len()], LossTerms::default()) } else { part_grads(&ctx, part)? };
    let like: Vec<_> = opt.params.iter().map(|(_, v, _, _)| v.as_tensor().clone()).collect();
    let (grads, terms) = ranks.reduce(local.0, local.1.to_array(), &like)?;
    Ok((grads, LossTerms::from_array(&terms)))
}

/// One worker's share of a batch.
struct Part {
    samples: Vec<super::data::Sample>,
    codes: Option<Vec<usize>>,
}

/// What every worker reads.
struct PartCtx<'a> {
    policy: &'a Policy,
    opt: &'a Lamb,
    strategy: &'a dyn Strategy,
    teacher: Option<&'a Policy>,
    /// The whole batch's size and how many of its samples come from the replay memory.
    batch: usize,
    memory_in_batch: usize,
    stage: usize,
}

/// Forward and backward of one part: PerAct's loss weighted by the part's share of the batch,
/// the strategy's extra term added (the training loss, summed here and nowhere else), and the
/// gradients of every variable the stage trains (frozen ones, and whatever only they need, get
/// none).
fn part_grads(ctx: &PartCtx, part: Part) -> Result<BatchGrads> {
    let dev = ctx.policy.device.clone();
    let share = part.samples.len() as f64 / ctx.batch as f64;
    let memory: Vec<bool> = part.samples.iter().map(|s| s.memory).collect();
    let batch = to_batch(part.samples, &ctx.policy.cfg, &dev)?;
    let codes = part.codes.map(|c| Codes::new(&c, &dev)).transpose()?;
    let at = Some(&batch.targets.voxel);
    let forward = |p: &Policy| p.forward(&batch.input, codes.as_ref(), at);
    let out = forward(ctx.policy)?;
    let q = q_loss(&out, &batch.targets)?;
    let mut loss = (q.total()? * share)?;
    let [trans, rot, grip, coll] = q.values()?.map(|v| v * share);
    let mut terms = LossTerms { trans, rot, grip, coll, extra: 0.0, ssr: 0.0, ssr_sem: 0.0 };
    // the teacher only where the strategy's loss will read it
    let t_out = match ctx.teacher {
        Some(t) if ctx.strategy.distils(&memory) => Some(forward(t)?),
        _ => None,
    };
    let extra = ctx.strategy.extra_loss(&LossInput {
        student: &out,
        teacher: t_out.as_ref(),
        memory: &memory,
        memory_in_batch: ctx.memory_in_batch,
        batch: ctx.batch,
        stage: ctx.stage,
    })?;
    if let Some(e) = extra {
        terms.extra = e.to_scalar::<f32>()? as f64;
        loss = (loss + e)?;
    }
    let (alpha, lambda1) = ctx.strategy.ssr().map_or((0.0, 0.0), |s| (s.alpha, s.lambda1));
    let teacher = ctx.teacher.zip(t_out.as_ref());
    if let Some(l) = super::ssr::ssr_loss(ctx.policy, &batch.samples, &out, teacher, alpha, lambda1)? {
        terms.ssr = (l.color + l.semantic) * share;
        terms.ssr_sem = l.semantic * share;
        loss = (loss + (l.loss * share)?)?;
    }
    // a loss of the weights alone: each part adds its share, so the batch adds it once
    if let Some(w) = ctx.strategy.weight_loss(&ctx.policy.map, ctx.stage)? {
        let w = (w * share)?;
        terms.extra += w.to_scalar::<f32>()? as f64;
        loss = (loss + w)?;
    }
    let grads = ctx.opt.collect(&loss.backward_with_frozen(ctx.opt.frozen_ids())?);
    Ok((grads, terms))
}

/// Learning rate at iteration `it` of a stage of `total`.
pub fn lr_at(base: f64, schedule: Schedule, warmup: u64, it: u64, total: u64) -> f64 {
    let warm = if warmup > 0 && it < warmup { (it + 1) as f64 / warmup as f64 } else { 1.0 };
    let decay = match schedule {
        Schedule::Constant => 1.0,
        Schedule::Cosine => {
            let span = total.saturating_sub(warmup).max(1) as f64;
            let t = it.saturating_sub(warmup) as f64 / span;
            0.5 * (1.0 + (std::f64::consts::PI * t.min(1.0)).cos())
        }
    };
    base * warm * decay
}

/// Open slots for the instructions of a stage's demos before training, in a fixed order, so the
/// optimiser knows from its first step which slots it trains (Algorithm 2 over the stage's
/// instructions; during training the bank keeps updating by Eq. 12 per sample). Records which
/// skill opened each slot, and the slot each instruction was routed to.
pub fn open_slots(
    policy: &mut Policy,
    data: &[&SkillData],
    enc: &TextEncoder,
    stage: usize,
    owners: &mut Vec<String>,
) -> Result<()> {
    let Some(bank) = policy.bank.as_mut() else { return Ok(()) };
    for sd in data {
        for ep in &sd.episodes {
            let r = bank.learn(&enc.encode(&ep.instruction)?.sentence, stage);
            if r.opened {
                owners.push(sd.skill.clone());
            }
            bank.record(r.code, stage, false);
        }
    }
    Ok(())
}

/// Add the variables of SEP slots that a batch of stage `m` was the first to route to (opened
/// now, or matched for the first time in this stage) to the optimiser, where the strategy says
/// they train, so a slot trains from the step that first reaches it.
pub fn train_routed_slots(
    opt: &mut Lamb,
    policy: &Policy,
    strategy: &dyn Strategy,
    m: usize,
    slots: &[usize],
) -> Result<()> {
    if slots.is_empty() {
        return Ok(());
    }
    let bank = policy.bank.as_ref();
    opt.extend(&policy.map, &|n| match Group::of(n) {
        Group::Slot(h) => slots.contains(&h) && strategy.trainable(n, m, bank),
        _ => false,
    })?;
    Ok(())
}

/// SEP's slot for each sample of a batch of stage `m`: with bank routing, Algorithm 2 on the
/// sample's instruction (Eq. 12 moves the matched key; a sample no key matches opens a slot, whose
/// owner is recorded); with oracle routing, the slot its skill opened. The second list holds the
/// slots this batch was the first in the stage to route to (`SkillBank::record`), which may train
/// from this step on. `data` are the stage's skills and `memory` the replay memory's, in the order
/// the batcher numbers them. `None` without a bank.
pub fn route_batch(
    policy: &mut Policy,
    routing: Routing,
    samples: &[super::data::Sample],
    data: &[&SkillData],
    memory: &[&SkillData],
    owners: &mut Vec<String>,
    m: usize,
) -> (Option<Vec<usize>>, Vec<usize>) {
    let mut first: Vec<usize> = Vec::new();
    let skill_of = |k: usize| if k < data.len() { &data[k].skill } else { &memory[k - data.len()].skill };
    let codes = match policy.bank.as_mut() {
        None => None,
        Some(bank) => Some(match routing {
            Routing::Bank => samples
                .iter()
                .map(|s| {
                    let r = bank.learn(&s.obs.lang.sentence, m);
                    if r.opened {
                        owners.push(skill_of(s.skill).clone());
                    }
                    if bank.record(r.code, m, s.memory) {
                        first.push(r.code);
                    }
                    r.code
                })
                .collect(),
            Routing::Oracle => samples
                .iter()
                .map(|s| {
                    let h = owners.iter().position(|o| o == skill_of(s.skill)).unwrap_or(0);
                    if bank.record(h, m, s.memory) {
                        first.push(h);
                    }
                    h
                })
                .collect(),
        }),
    };
    (codes, first)
}

/// Cut the log back to the lines up to (stage, iteration): a resumed run logs each iteration once.
pub fn truncate_log(path: &Path, stage: usize, iter: u64) -> Result<()> {
    if !path.exists() {
        return Ok(());
    }
    let text = std::fs::read_to_string(path)?;
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<LogLine>(l).is_ok_and(|x| x.stage < stage || (x.stage == stage && x.iter <= iter))
        })
        .collect();
    let mut out = kept.join("\n");
    if !out.is_empty() {
        out.push('\n');
    }
    crate::util::write_atomic(path, out.as_bytes())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::data::synthetic_samples;
    use crate::train::lamb::LambConfig;

    fn nbagent(slots: crate::strategy::nbagent::SlotRule) -> crate::strategy::nbagent::NbAgent {
        crate::strategy::nbagent::NbAgent {
            lambda: 0.2,
            tau: 2.0,
            delta: 0.8,
            slots,
            sep: true,
            lora_first_stage: true,
            latent_init: Default::default(),
            ssr: None,
        }
    }

    #[test]
    fn a_slot_opened_mid_stage_trains_in_that_stage() {
        let cfg = crate::config::setting::load_model("tiny").unwrap();
        let mut policy = Policy::new(&cfg, crate::model::perceiver::ModelKind::Sep, 0).unwrap();
        let strategy = nbagent(crate::strategy::nbagent::SlotRule::Opened);
        let bank = policy.bank.as_mut().unwrap();
        let mut l = vec![0.0f32; cfg.lang_dim];
        l[0] = 1.0;
        assert!(bank.learn(&l, 0).opened);
        let bank = policy.bank.clone();
        let mut opt =
            Lamb::new(&policy.map, LambConfig::default(), &|n| strategy.trainable(n, 0, bank.as_ref())).unwrap();
        // mid-stage, an instruction orthogonal to every key opens slot 1
        let mut l2 = vec![0.0f32; cfg.lang_dim];
        l2[1] = 1.0;
        let r = policy.bank.as_mut().unwrap().learn(&l2, 0);
        assert!(r.opened && r.code == 1);
        let held = |opt: &Lamb| opt.params.iter().filter(|p| Group::of(&p.0) == Group::Slot(1)).count();
        assert_eq!(held(&opt), 0);
        train_routed_slots(&mut opt, &policy, &strategy, 0, &[1]).unwrap();
        assert!(held(&opt) > 0);
        // one step on samples routed to it moves its latents
        let get = |p: &Policy| {
            p.map.data().lock().unwrap()["sep.latents.1"].as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()
        };
        let before = get(&policy);
        let samples = synthetic_samples(cfg.grid, cfg.lang_len, 2);
        let (grads, _) = batch_grads(&policy, &opt, samples, Some(&[1, 1]), 1, &strategy, None, 0).unwrap();
        opt.step_with(&grads, 1e-2, 10.0).unwrap();
        assert_ne!(before, get(&policy), "the new slot's latents did not train");
        // a slot opened in an earlier stage is not added (it stays frozen)
        let n = opt.params.len();
        train_routed_slots(&mut opt, &policy, &strategy, 1, &[0]).unwrap();
        assert_eq!(opt.params.len(), n);
    }

    /// Under each `[sep] trains` rule, stage 1 trains exactly its rule's slots: slots 0-2 opened
    /// in stage 0, then in stage 1 slot 0 matched by a new skill, slot 1 reached only by memory
    /// samples, slot 2 not reached, and slot 3 opened.
    #[test]
    fn each_slot_rule_trains_its_slots() {
        use crate::strategy::nbagent::SlotRule;
        let cfg = crate::config::setting::load_model("tiny").unwrap();
        let mut policy = Policy::new(&cfg, crate::model::perceiver::ModelKind::Sep, 0).unwrap();
        let bank = policy.bank.as_mut().unwrap();
        let key = |i: usize| {
            let mut l = vec![0.0f32; cfg.lang_dim];
            l[i] = 1.0;
            l
        };
        for (i, stage) in [(0, 0), (1, 0), (3, 0)] {
            bank.learn(&key(i), stage);
        }
        assert_eq!(bank.learn(&key(5), 1).code, 3);
        bank.record(3, 1, false);
        bank.record(0, 1, false);
        bank.record(1, 1, true);
        let bank = policy.bank.clone();
        for (rule, want) in
            [(SlotRule::Opened, vec![3]), (SlotRule::Routed, vec![0, 3]), (SlotRule::RoutedAndMemory, vec![0, 1, 3])]
        {
            let s = nbagent(rule);
            let mut got: Vec<usize> =
                (0..cfg.bank_slots).filter(|&h| s.trainable(&format!("sep.latents.{h}"), 1, bank.as_ref())).collect();
            got.dedup();
            assert_eq!(got, want, "{rule:?}");
            // the trunk stays frozen after stage 0 whatever the rule
            assert!(!s.trainable("self_attn0.attn.to_qkv.weight", 1, bank.as_ref()));
            assert!(s.trainable("self_attn0.attn.to_qkv.weight", 0, bank.as_ref()));
        }
    }
}
