//! The experiment report's `report.md`: the setting, what was chosen on validation, the
//! answers on test, the levers and every method, as markdown tables.

use super::super::choice::{spearman, Choice};
use super::super::method_stats::{at, MethodStats};
use super::super::stats::Estimate;
use super::{Plot, Report};
use metastep_common::experiment::{PhaseCost, DEFAULT_PREFIX, HINDSIGHT};
use metastep_method::pipeline::mean_after_start;
use std::fmt::Write as _;

impl<'a> Report<'a> {
    /// `report.md`: the setting, what was chosen on validation, the answers on test, the
    /// levers, every method, the importances and the plots.
    pub(super) fn markdown(&self, plots: &[Plot]) -> String {
        let mut md = self.introduction();
        self.choices_table(&mut md);
        self.choice_stability(&mut md);
        let _ = writeln!(md, "\n## Answers (test contexts)\n");
        if let Some(fqi) = self.fqi() {
            self.answers(&mut md, fqi);
            self.shift_table(&mut md, fqi);
        }
        self.ceilings(&mut md);
        self.step_effects_table(&mut md);
        if let Some(thesis) = self.thesis {
            self.levers_table(&mut md, thesis);
        }
        let _ = writeln!(md);
        self.methods_table(&mut md);
        let mut ranked = self.main_importances();
        if !ranked.is_empty() {
            ranked.sort_by(|a, b| b.2.mean.total_cmp(&a.2.mean));
            let _ = writeln!(
                md,
                "\nFeature importances of {}'s last iteration, highest first: {}.",
                ranked[0].0,
                ranked
                    .iter()
                    .take(8)
                    .map(|i| format!("{} {:.3}", i.1, i.2.mean))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        self.budget_table(&mut md);
        let _ = writeln!(md, "\n## Plots\n");
        for (file, caption) in plots {
            let _ = writeln!(md, "{caption}:\n\n![{caption}](plots/{file})\n");
        }
        let _ = writeln!(
            md,
            "Every number here comes from `summary.csv`, `curves.csv`, `regret.csv`, `step_sizes.csv` \
             and `importances_summary.csv`, which `metastep report --run DIR` rebuilds from \
             `evaluations.csv` and `importances.csv`."
        );
        md
    }

    /// What was chosen of each family, on which contexts, and how it did on test.
    fn choices_table(&self, md: &mut String) {
        let _ = writeln!(md, "## Chosen on validation, reported on test\n");
        if self.validation.is_empty() {
            let _ = writeln!(
                md,
                "This experiment has no validation contexts: the learned rule is the thesis's \
                 method, and each baseline's best value below was chosen **on the reported \
                 contexts**, which flatters the baselines.\n"
            );
        }
        let with_optimum = self.optimum_j.is_some();
        let _ = writeln!(
            md,
            "| what was chosen | chosen | validation mean J@1..{t} | test mean J@1..{t} | test J@{t} |{}\n| --- | --- | ---: | ---: | ---: |{}",
            if with_optimum { " test regret to the per-context optimum |" } else { "" },
            if with_optimum { " ---: |" } else { "" },
            t = self.t_max
        );
        let rows = self.choices.iter().map(|c| {
            let edge = if self.at_grid_edge(c) {
                " (at its grid's edge)"
            } else {
                ""
            };
            (
                c.family.label,
                format!("{}{edge}", c.method.name),
                c.validation,
                c.method,
            )
        });
        let oracle = self
            .reference
            .oracle
            .map(|o| ("(the ceiling of one-step choice)", o.name.clone(), None, o));
        let hindsight = self
            .find(HINDSIGHT)
            .map(|h| ("(the best schedule in hindsight)", h.name.clone(), None, h));
        for (label, name, validation, s) in rows.chain(oracle).chain(hindsight) {
            let optimum = if with_optimum {
                format!(" {} |", s.optimum_regret.show())
            } else {
                String::new()
            };
            let _ = writeln!(
                md,
                "| {label} | {name} | {} | {} | {} |{optimum}",
                validation.map(|v| v.show()).unwrap_or_else(|| "—".into()),
                s.mean_j.show(),
                at(&s.curve, self.t_max).show()
            );
        }
    }

    /// How well validation ranks the learned rule's candidates: Spearman's ρ between their
    /// validation and test means, and where the chosen one ranks on test.
    fn choice_stability(&self, md: &mut String) {
        let Some(fqi) = self.choices.iter().find(|c| c.family.key == "fqi") else {
            return;
        };
        let pairs: Vec<(String, f64, f64)> = self
            .stats
            .iter()
            .filter(|s| (fqi.family.member)(&s.name))
            .filter_map(|s| {
                let v = self.validation_of(&s.name)?.mean_j.mean;
                Some((s.name.clone(), v, s.mean_j.mean))
            })
            .filter(|(_, v, t)| v.is_finite() && t.is_finite())
            .collect();
        if pairs.len() < 3 {
            return;
        }
        let rho = spearman(&pairs.iter().map(|p| (p.1, p.2)).collect::<Vec<_>>());
        let rank = 1 + pairs
            .iter()
            .filter(|p| p.2 > fqi.method.mean_j.mean)
            .count();
        let _ = writeln!(
            md,
            "\nHow stable the learned rule's choice is: over its {} candidates, the rank \
             correlation (Spearman) between validation and test mean J is {rho:.2}; the chosen \
             {} ranks {rank} of {} on test.",
            pairs.len(),
            fqi.method.name,
            pairs.len()
        );
    }

    /// Every chosen row on the shifted contexts, against the chosen learned rule, paired by
    /// seed: choices made on validation, inside the training box, scored outside it.
    fn shift_table(&self, md: &mut String, fqi: &MethodStats) {
        let on_shift = |name: &str| self.shift.iter().find(|s| s.name == name);
        let Some(fqi_shift) = on_shift(&fqi.name) else {
            return;
        };
        let Some(box_) = &self.config.eval.shift else {
            return;
        };
        let _ = writeln!(
            md,
            "\n## Shifted contexts (outside the training box)\n\n{} contexts drawn uniformly \
             from {:?}..{:?} outside the training box; every choice is the one made on \
             validation, inside the box.\n\n| chosen | shift mean J@1..{t} | {} − it, paired (shift) | does it beat it? |\n| --- | ---: | ---: | --- |",
            box_.contexts,
            box_.low,
            box_.high,
            fqi.name,
            t = self.t_max
        );
        for c in self.choices.iter() {
            let Some(s) = on_shift(&c.method.name) else {
                continue;
            };
            let paired = fqi_shift.paired(s, mean_after_start);
            let verdict = if c.family.key == "fqi" {
                String::new()
            } else {
                paired_verdict(&paired).to_string()
            };
            let _ = writeln!(
                md,
                "| {} | {} | {} | {verdict} |",
                c.method.name,
                s.mean_j.show(),
                paired.show()
            );
        }
    }

    /// How far each chosen row is from the ceilings: its share of the hindsight schedule's
    /// gain over the best fixed α, and its regret to the per-context optimum.
    fn ceilings(&self, md: &mut String) {
        let (Some(ceiling), Some(fixed)) = (self.find(HINDSIGHT), self.best_fixed) else {
            return;
        };
        let gain = ceiling.mean_j.mean - fixed.mean_j.mean;
        // With a per-context optimum: a phrase, a column and its rule more.
        let optimum = match self.optimum_j {
            Some(_) => (
                " and its regret to the per-context optimum",
                " regret to the optimum |",
                " ---: |",
            ),
            None => ("", "", ""),
        };
        let _ = writeln!(
            md,
            "\n## Ceilings (test contexts)\n\nThe best step-size schedule in hindsight (a beam \
             search over h₁…h_{t} on every test context with the rules' own training batches, \
             every constant schedule of its grid competing, ranked on scoring batches of its \
             own and then scored on the rules' scoring batches; {:.0} extra trajectories per \
             meta-episode) reaches a mean J of {}, {gain:.3} above the best fixed α, {}. Each \
             chosen row's share of that gain (1 = the ceiling, 0 = the best fixed α){}:\n\n\
             | chosen | mean J@1..{t} | share of the hindsight gain |{}\n| --- | ---: | ---: |{}",
            ceiling.extra.mean,
            ceiling.mean_j.show(),
            fixed.name,
            optimum.0,
            optimum.1,
            optimum.2,
            t = self.t_max
        );
        let rows = self
            .choices
            .iter()
            .map(|c| c.method)
            .chain(self.reference.oracle);
        for s in rows.chain(std::iter::once(ceiling)) {
            let optimum = if self.optimum_j.is_some() {
                format!(" {} |", s.optimum_regret.show())
            } else {
                String::new()
            };
            let _ = writeln!(
                md,
                "| {} | {} | {:.2} |{optimum}",
                s.name,
                s.mean_j.show(),
                (s.mean_j.mean - fixed.mean_j.mean) / gain
            );
        }
    }

    /// What the chosen rows' steps did: the mean exact KL per step and ‖Δθ‖.
    fn step_effects_table(&self, md: &mut String) {
        let mean = |v: &[Estimate]| v.iter().map(|e| e.mean).sum::<f64>() / v.len() as f64;
        let rows: Vec<&MethodStats> = self
            .choices
            .iter()
            .map(|c| c.method)
            .chain(self.reference.oracle)
            .chain(self.find(HINDSIGHT))
            .filter(|s| !s.kl.is_empty())
            .collect();
        if rows.is_empty() {
            return;
        }
        let _ = writeln!(
            md,
            "\n## What a step did (test contexts)\n\nThe exact KL(π_θ ‖ π_θ′) of each step, \
             averaged over the states of the batch that chose it, and ‖Δθ‖; per method and \
             meta-step in `step_sizes.csv`.\n\n| method | mean h | mean KL per step | largest mean KL (at t) | mean ‖Δθ‖ |\n| --- | ---: | ---: | ---: | ---: |"
        );
        for s in rows {
            let (t, top) =
                s.kl.iter()
                    .enumerate()
                    .max_by(|a, b| a.1.mean.total_cmp(&b.1.mean))
                    .map(|(i, e)| (i + 1, e.mean))
                    .unwrap_or((0, f64::NAN));
            let _ = writeln!(
                md,
                "| {} | {:.3} | {:.4} | {top:.4} ({t}) | {:.3} |",
                s.name,
                mean(&s.step_size),
                mean(&s.kl),
                mean(&s.step_norm)
            );
        }
    }

    /// Whether a choice is the smallest or largest value its family tried.
    fn at_grid_edge(&self, c: &Choice<'_>) -> bool {
        let value = |name: &str| -> Option<f64> {
            let inner = name.split_once('(')?.1.strip_suffix(')')?;
            inner.parse().ok()
        };
        let values: Vec<f64> = self
            .stats
            .iter()
            .filter(|s| (c.family.member)(&s.name))
            .filter_map(|s| value(&s.name))
            .collect();
        match value(&c.method.name) {
            Some(v) if values.len() > 2 => {
                let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
                let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                v == lo || v == hi
            }
            _ => false,
        }
    }

    /// The title and the paragraph that defines every column.
    fn introduction(&self) -> String {
        let (config, info, t_max) = (self.config, self.info, self.t_max);
        let mut md = String::new();
        let _ = writeln!(
            md,
            "# metastep experiment: {}{}\n",
            config.env,
            info.preset
                .as_ref()
                .map(|p| format!(" (preset `{p}`)"))
                .unwrap_or_default()
        );
        let _ = writeln!(
            md,
            "{} of {} seeds scored (root seeds {}..{}); {} held-out contexts per seed, the same for \
             every method; {} meta-steps. J(θ_t) is scored at every meta-step on an independent \
             batch of {} trajectories with the same random numbers for every method. ± is the half-width \
             of a 95% Student-t interval over seeds. Regret: the best J seen on a context (any \
             method, any step) minus J(θ_t), averaged over contexts and steps 1..{t_max}. Drops: meta-steps \
             per meta-episode where J fell by more than {}. Steps to 90%: the first meta-step whose \
             mean J reaches J₀ + 0.9·(oracle's final J − J₀); oracle gain fraction: (mean J − J₀) / \
             (oracle's mean J − J₀), with J₀ = {:.3} the common start. {}\n",
            self.ev.seeds.len(),
            info.seeds,
            info.base_seed,
            info.base_seed + info.seeds.saturating_sub(1) as u64,
            config.eval.contexts,
            t_max,
            config.eval.score_batch,
            config.eval.drop,
            self.reference.j0,
            if self.validation.is_empty() {
                "There are no validation contexts.".to_string()
            } else {
                format!(
                    "Every choice (the FQI variant and iteration, the fixed α, the trust region's \
                     and the line search's δ, the KL target, HOOF's bound) was made on {} validation contexts, drawn from streams disjoint from the {} \
                     test contexts that every table reports.",
                    config.eval.validation_contexts, config.eval.contexts
                )
            }
        );
        if let Some(used) = &info.pretrained {
            let card = &used.card;
            let _ = writeln!(
                md,
                "The learned rule is the shipped rule `{}` (`pretrained`): meta-trained once on \
                 the {} families {} ({} meta-episodes each, {} tuples; {:.2e} environment steps), \
                 its caution κ = {} chosen on those families' validation contexts ({:.2e} \
                 environment steps). This experiment meta-trained nothing: every row's cost \
                 here is its scoring, and tuning a baseline is choosing its member on \
                 validation. The rows named `{DEFAULT_PREFIX}…` are baselines at the defaults \
                 their libraries ship, chosen by nobody.\n",
                used.name,
                card.families.len(),
                card.families.join(", "),
                card.meta_episodes,
                card.tuples,
                card.meta_training_steps as f64,
                card.kappa,
                card.choice_steps as f64,
            );
        }
        if let Some(j) = self.optimum_j {
            let _ = writeln!(
                md,
                "The best linear policy found on each test context (a grid search over θ, \
                 refined in rounds, its J scored on a fresh batch: `optimum.csv`) reaches a mean \
                 J of {j:.3}; regret to the per-context optimum is that J minus J(θ_t), averaged \
                 over contexts and meta-steps 1..{}.\n",
                self.t_max
            );
        }
        md
    }

    /// Where the time went (`experiment.json`'s budget): each phase's wall and CPU time,
    /// how busy the cores were, its environment steps, and the whole against its floor.
    fn budget_table(&self, md: &mut String) {
        let budget = &self.info.budget;
        if budget.phases.is_empty() {
            return;
        }
        let cores = budget.cores;
        // The reports' own phase stays in `experiment.json`: a report rebuilt from the same
        // folder is the same report.
        let phases: Vec<(&String, &PhaseCost)> = budget
            .phases
            .iter()
            .filter(|(name, _)| *name != "reports")
            .collect();
        let mut total = PhaseCost::default();
        for (_, cost) in &phases {
            total.add(**cost);
        }
        let _ = writeln!(
            md,
            "\n## Where the time went\n\nWall and CPU seconds (this process and the jobs' \
             processes) per phase, summed over the seeds scored; core use is CPU seconds per \
             wall second and core ({cores} cores); `experiment.json` also has the reports' \
             time.\n\n\
             | phase | wall s | share | CPU s | core use | environment steps |\n\
             | --- | ---: | ---: | ---: | ---: | ---: |"
        );
        let all = "all".to_string();
        for (name, cost) in phases.into_iter().chain([(&all, &total)]) {
            let _ = writeln!(
                md,
                "| {name} | {:.1} | {:.0}% | {:.1} | {:.0}% | {} |",
                cost.seconds,
                100.0 * cost.seconds / total.seconds.max(1e-9),
                cost.cpu_seconds,
                100.0 * cost.utilisation(cores),
                cost.env_steps
            );
        }
        if let (Some(speed), Some(floor)) = (
            budget.env_steps_per_s,
            budget.floor_seconds(total.env_steps),
        ) {
            let _ = writeln!(
                md,
                "\nThe environment alone steps {:.1} M steps/s on one core of this machine \
                 (random actions); the floor, every step of the experiment at that speed on \
                 every core, is {floor:.1} s: the experiment took {:.1}× its floor.",
                speed / 1e6,
                total.seconds / floor.max(1e-9)
            );
        }
    }

    /// One row per method.
    fn methods_table(&self, md: &mut String) {
        let t_max = self.t_max;
        let _ = writeln!(md, "## Every method (test contexts)\n");
        let mut header = format!("| method | mean J@1..{t_max} |");
        let mut rule = "| --- | ---: |".to_string();
        for t in &self.checkpoints {
            let _ = write!(header, " J@{t} |");
            rule += " ---: |";
        }
        let _ = writeln!(
            md,
            "{header} regret | drops | steps to 90% oracle | oracle gain fraction | extra trajectories |\n{rule} ---: | ---: | ---: | ---: | ---: |"
        );
        for s in self.stats {
            let mark = match self.chosen_key(&s.name) {
                Some("fixed") => " **(best fixed)**",
                Some(_) => " **(chosen)**",
                None => "",
            };
            let mut line = format!("| {}{mark} | {} |", s.name, s.mean_j.show());
            for &t in &self.checkpoints {
                let _ = write!(line, " {} |", at(&s.curve, t).show());
            }
            let _ = writeln!(
                md,
                "{line} {} | {} | {} | {} | {:.0} |",
                s.mean_regret.show(),
                s.drops.show(),
                self.reference
                    .steps_to_90(s)
                    .map(|t| t.to_string())
                    .unwrap_or_else(|| "—".into()),
                self.reference
                    .gain_fraction(s)
                    .map(|f| format!("{f:.2}"))
                    .unwrap_or_default(),
                s.extra.mean
            );
        }
    }

    /// Does the chosen FQI row beat the thesis's method and each chosen baseline, paired by
    /// seed on the test contexts, and how much of the oracle's gain does it reach.
    fn answers(&self, md: &mut String, fqi: &MethodStats) {
        let t_max = self.t_max;
        let mut others: Vec<(String, &MethodStats)> = Vec::new();
        if let Some(t) = self.thesis.filter(|t| t.name != fqi.name) {
            let what = if t.name == metastep_common::pretrained::METHOD {
                "the shipped rule at its own κ"
            } else {
                "the thesis's method"
            };
            others.push((format!("{what}, {}", t.name), t));
        }
        for c in self.choices.iter().filter(|c| c.family.key != "fqi") {
            others.push((
                format!("the best {}, {}", c.family.label, c.method.name),
                c.method,
            ));
        }
        let alpha_t = format!("{}/t", self.config.eval.decreasing_alpha);
        others.extend(self.find(&alpha_t).map(|s| (alpha_t.clone(), s)));
        for s in self.stats {
            if let Some(rule) = s.name.strip_prefix(DEFAULT_PREFIX) {
                others.push((format!("{rule} at its library's default"), s));
            }
        }
        for (label, o) in others {
            let paired = fqi.paired(o, mean_after_start);
            let _ = writeln!(
                md,
                "- Does {} beat {label}? Mean J over meta-steps 1..{t_max}: {} against {}; \
                 paired by seed, difference {}: {}.",
                fqi.name,
                fqi.mean_j.show(),
                o.mean_j.show(),
                paired.show(),
                paired_verdict(&paired)
            );
        }
        if let Some(f) = self.reference.gain_fraction(fqi) {
            let _ = writeln!(
                md,
                "- {} reaches {:.0}% of the lookahead oracle's gain (mean J over meta-steps 1..{t_max}); the oracle paid {:.0} extra trajectories per meta-episode for it.",
                fqi.name,
                100.0 * f,
                self.reference.oracle.map(|o| o.extra.mean).unwrap_or(f64::NAN)
            );
        }
    }

    /// Every variant of the learned rule against the thesis's method, paired by seed on
    /// the validation and on the test contexts: what each lever moved.
    fn levers_table(&self, md: &mut String, thesis: &MethodStats) {
        let t = self.t_max;
        let _ = writeln!(
            md,
            "\n## Levers: every variant of the learned rule against {}\n\n\
             | variant | validation mean J@1..{t} | − {0}, paired (validation) | test mean J@1..{t} | − {0}, paired (test) |\n| --- | ---: | ---: | ---: | ---: |",
            thesis.name
        );
        let v_thesis = self.validation_of(&thesis.name);
        for s in self.stats.iter().filter(|s| s.name.starts_with("fqi")) {
            let v = self.validation_of(&s.name);
            let v_paired = match (v, v_thesis) {
                (Some(v), Some(vt)) => v.paired(vt, mean_after_start).show(),
                _ => "—".into(),
            };
            let _ = writeln!(
                md,
                "| {}{} | {} | {v_paired} | {} | {} |",
                s.name,
                if self.chosen_key(&s.name) == Some("fqi") {
                    " **(chosen)**"
                } else {
                    ""
                },
                v.map(|v| v.mean_j.show()).unwrap_or_else(|| "—".into()),
                s.mean_j.show(),
                s.paired(thesis, mean_after_start).show()
            );
        }
    }
}

/// What a paired difference says: above 0, below 0, or not shown, by its 95% interval.
fn paired_verdict(d: &Estimate) -> &'static str {
    if !d.half.is_finite() {
        "no interval (one seed)"
    } else if d.low() > 0.0 {
        "yes (the 95% interval is above 0)"
    } else if d.high() < 0.0 {
        "no: it is lower (the 95% interval is below 0)"
    } else {
        "not shown (the 95% interval contains 0)"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn estimate(mean: f64, half: f64) -> Estimate {
        Estimate { mean, half }
    }

    #[test]
    fn a_paired_difference_counts_only_when_its_interval_excludes_zero() {
        assert_eq!(
            paired_verdict(&estimate(0.5, 0.4)),
            "yes (the 95% interval is above 0)"
        );
        assert_eq!(
            paired_verdict(&estimate(-0.5, 0.4)),
            "no: it is lower (the 95% interval is below 0)"
        );
        assert_eq!(
            paired_verdict(&estimate(0.5, 0.6)),
            "not shown (the 95% interval contains 0)"
        );
        assert_eq!(
            paired_verdict(&estimate(1.0, f64::NAN)),
            "no interval (one seed)"
        );
    }
}
