//! How the generated families of the cross-task suite got their h_max: each fixed step
//! 2⁻⁶ … 2⁴ scored on the family's 20 validation contexts (never its test contexts), as a
//! user who widens the range until the best fixed step lies inside it would.
//!
//! ```sh
//! cargo run --release -p metastep-method --example suite_ranges
//! ```

use metastep_method::pipeline::{self, Split};
use metastep_method::schedule::{Fixed, StepSizeRule};
use metastep_method::{registry, suite};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    registry::install(suite::registry()?);
    let steps: Vec<f64> = (-6..=4).map(|k| 2f64.powi(k)).collect();
    println!("family,h,validation mean J");
    for spec in suite::generated_specs() {
        let family = suite::Family {
            name: spec.name(),
            env: spec.name(),
            sigma: 1.0,
            h_max: 16.0,
        };
        let c = family.config(1, 0)?;
        let rules: Vec<Fixed> = steps.iter().map(|&h| Fixed(h)).collect();
        let refs: Vec<&dyn StepSizeRule> = rules.iter().map(|r| r as &dyn StepSizeRule).collect();
        let eval = pipeline::evaluate_in(&c, Split::Validation, &refs);
        for (h, curve) in steps.iter().zip(&eval.curves) {
            let scores = curve.scores();
            let j = scores.iter().sum::<f64>() / scores.len() as f64;
            println!("{},{h},{j:.4}", spec.name());
        }
    }
    Ok(())
}
