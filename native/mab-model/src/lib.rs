//! The MAB network (Zhu, Zhang, Xiao, "Attention-Based Recurrent Autoencoder for Motion
//! Capture Denoising") in candle: configuration, layers, the model file, preprocessing,
//! training and windowed inference.
//!
//! Feature `network` (on by default) brings the network and candle. Without it the crate keeps
//! what needs no tensors: [`config`], [`preprocess`], [`data`], the model file's byte handling
//! ([`modelfile::decode`] and [`modelfile::encode`]) and [`default_model_bytes`].

#![forbid(unsafe_code)]

#[cfg(feature = "network")]
pub mod attention;
#[cfg(feature = "network")]
pub mod bilstm;
pub mod config;
pub mod data;
#[cfg(feature = "network")]
pub mod dense;
pub mod error;
#[cfg(feature = "network")]
pub mod infer;
pub mod methods;
pub mod modelfile;
#[cfg(feature = "network")]
pub mod network;
pub mod preprocess;
#[cfg(feature = "network")]
pub mod profile;
#[cfg(feature = "network")]
mod simd;
#[cfg(feature = "network")]
pub mod train;

/// The default model's file, embedded at build time (see `build.rs`), if this build has one.
pub fn default_model_bytes() -> Option<&'static [u8]> {
    #[cfg(mab_default_model)]
    {
        Some(include_bytes!(env!("MAB_DEFAULT_MODEL_PATH")))
    }
    #[cfg(not(mab_default_model))]
    {
        None
    }
}
