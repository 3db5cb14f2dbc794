//! dora entry point of the `action-prior` operator.
fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<action_prior::ActionPriorNode>()
}
