//! The replay memory of continual training: a few episodes of every old skill (the paper keeps
//! 4; settings use 2, 4 or 6), chosen by a pluggable rule (random by seed now; iCaRL's herding
//! joins it with that baseline), saved with the run as JSON.

use rand::seq::SliceRandom;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum MemoryError {
    #[error("memory size {0} episodes per skill is not allowed: a value between 1 and 64")]
    BadSize(usize),
    #[error("cannot write replay memory {path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot read replay memory {path}: {reason}")]
    Read { path: PathBuf, reason: String },
}

/// One stored episode.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeRef {
    pub file: PathBuf,
    pub variation: usize,
    pub seed: u64,
}

/// How the memory picks the episodes it keeps of a skill.
pub trait SelectionRule {
    /// Indices into `candidates`, `n` of them (all if there are fewer).
    fn select(&self, skill: &str, candidates: &[EpisodeRef], n: usize) -> Vec<usize>;
    fn name(&self) -> &'static str;
}

pub use crate::config::setting::DEFAULT_MEMORY_PER_SKILL as DEFAULT_PER_SKILL;

/// Uniformly at random, from a seed (the same seed keeps the same episodes).
#[derive(Debug, Clone, Copy)]
pub struct RandomSelection {
    pub seed: u64,
}

impl SelectionRule for RandomSelection {
    fn select(&self, skill: &str, candidates: &[EpisodeRef], n: usize) -> Vec<usize> {
        let mut idx: Vec<usize> = (0..candidates.len()).collect();
        idx.shuffle(&mut crate::util::rng_for(self.seed, &format!("memory/{skill}")));
        idx.truncate(n);
        idx.sort_unstable();
        idx
    }
    fn name(&self) -> &'static str {
        "random"
    }
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayMemory {
    pub per_skill: usize,
    pub rule: String,
    /// Skill -> kept episodes, in the order skills were added.
    pub skills: BTreeMap<String, Vec<EpisodeRef>>,
    pub order: Vec<String>,
}

impl ReplayMemory {
    pub fn new(per_skill: usize, rule: &dyn SelectionRule) -> Result<ReplayMemory, MemoryError> {
        if !(1..=64).contains(&per_skill) {
            return Err(MemoryError::BadSize(per_skill));
        }
        Ok(ReplayMemory { per_skill, rule: rule.name().to_string(), skills: BTreeMap::new(), order: Vec::new() })
    }

    /// After a stage: keep `per_skill` of a new skill's episodes.
    pub fn add_skill(&mut self, skill: &str, candidates: &[EpisodeRef], rule: &dyn SelectionRule) {
        let kept = rule.select(skill, candidates, self.per_skill).into_iter().map(|i| candidates[i].clone()).collect();
        if self.skills.insert(skill.to_string(), kept).is_none() {
            self.order.push(skill.to_string());
        }
    }

    /// Every kept episode, skills in the order they were learned.
    pub fn episodes(&self) -> impl Iterator<Item = (&str, &EpisodeRef)> {
        self.order.iter().flat_map(move |s| self.skills[s].iter().map(move |e| (s.as_str(), e)))
    }

    pub fn len(&self) -> usize {
        self.skills.values().map(Vec::len).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn save(&self, path: &Path) -> Result<(), MemoryError> {
        let text = serde_json::to_string_pretty(self).map_err(|e| MemoryError::Write {
            path: path.to_path_buf(),
            source: std::io::Error::other(e.to_string()),
        })?;
        crate::util::write_atomic(path, text.as_bytes())
            .map_err(|source| MemoryError::Write { path: path.to_path_buf(), source })
    }

    pub fn load(path: &Path) -> Result<ReplayMemory, MemoryError> {
        let read_err = |reason: String| MemoryError::Read { path: path.to_path_buf(), reason };
        let text = std::fs::read_to_string(path).map_err(|e| read_err(e.to_string()))?;
        let m: ReplayMemory = serde_json::from_str(&text).map_err(|e| read_err(e.to_string()))?;
        if !(1..=64).contains(&m.per_skill) || m.order.len() != m.skills.len() {
            return Err(read_err("inconsistent contents".into()));
        }
        Ok(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn candidates(n: usize) -> Vec<EpisodeRef> {
        (0..n)
            .map(|i| EpisodeRef { file: format!("ep_{i:04}.safetensors").into(), variation: i % 3, seed: i as u64 })
            .collect()
    }

    #[test]
    fn keeps_n_per_skill_chosen_by_seed() {
        let rule = RandomSelection { seed: 7 };
        let mut m = ReplayMemory::new(4, &rule).unwrap();
        m.add_skill("open_drawer", &candidates(20), &rule);
        m.add_skill("lamp_on", &candidates(20), &rule);
        m.add_skill("tiny", &candidates(2), &rule);
        assert_eq!(m.skills["open_drawer"].len(), 4);
        assert_eq!(m.skills["tiny"].len(), 2, "all of a skill with fewer episodes");
        assert_eq!(m.len(), 10);
        assert_eq!(m.episodes().next().unwrap().0, "open_drawer", "learning order kept");
        // the same seed keeps the same episodes; another seed others
        let mut again = ReplayMemory::new(4, &rule).unwrap();
        again.add_skill("open_drawer", &candidates(20), &rule);
        assert_eq!(again.skills["open_drawer"], m.skills["open_drawer"]);
        let other = RandomSelection { seed: 8 };
        let mut m2 = ReplayMemory::new(4, &other).unwrap();
        m2.add_skill("open_drawer", &candidates(20), &other);
        assert_ne!(m2.skills["open_drawer"], m.skills["open_drawer"]);
        // different skills get different draws from one seed
        assert_ne!(m.skills["open_drawer"], m.skills["lamp_on"]);
    }

    #[test]
    fn saves_and_loads_with_the_run() {
        let rule = RandomSelection { seed: 1 };
        let mut m = ReplayMemory::new(2, &rule).unwrap();
        m.add_skill("stack_wine", &candidates(5), &rule);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("memory.json");
        m.save(&p).unwrap();
        assert_eq!(ReplayMemory::load(&p).unwrap(), m);
        std::fs::write(&p, "{\"per_skill\": 2").unwrap();
        let err = ReplayMemory::load(&p).unwrap_err().to_string();
        assert!(err.contains("memory.json"), "{err}");
    }

    #[test]
    fn size_zero_is_refused() {
        assert!(matches!(ReplayMemory::new(0, &RandomSelection { seed: 0 }), Err(MemoryError::BadSize(0))));
    }
}
