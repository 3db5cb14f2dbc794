//! The operators built into unimpa, so `graph check` knows their schemas
//! without running them.

use unimpa_msg::{NodeSchema, Operator};

pub fn schemas() -> Vec<NodeSchema> {
    vec![
        dataset_recorder::Recorder::schema(),
        chunk_broker::ChunkBroker::schema(),
        vlm_prefix::VlmPrefix::schema(),
        flow_denoiser::FlowDenoiser::schema(),
        dataset_loader::DatasetLoader::schema(),
        policy_trainer::node::TrainerNode::schema(),
        vjepa_encoder::VJepaEncoderNode::schema(),
        vjepa_pretrainer::node::schema(),
        memory_trainer::node::schema(),
        action_prior::ActionPriorNode::schema(),
        visual_memory::VisualMemoryNode::schema(),
        trigger_gate::TriggerGate::schema(),
        world_expert::WorldExpert::schema(),
        pixel_future::PixelFutureNode::schema(),
        memory_writer::MemoryWriterNode::schema(),
        safety_envelope::SafetyNode::schema(),
        observation_sync::ObservationSync::schema(),
        #[cfg(feature = "iceoryx2")]
        iceoryx2_bridge::Iceoryx2Bridge::schema(),
    ]
}
