//! `metastep`: runs a whole job — learner, evaluator and samplers as child processes over
//! shared memory — adds samplers to a running job, and is each of those processes itself
//! (`metastep sampler|learner|evaluator …`), so that one built binary is all a run needs.
//! A binary of a user's own environments is the same with `metastep::main_with(registry)`.

fn main() -> std::process::ExitCode {
    metastep::main()
}
