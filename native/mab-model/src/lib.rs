//! The MAB network (Zhu, Zhang, Xiao, "Attention-Based Recurrent Autoencoder for Motion
//! Capture Denoising") in candle: configuration, layers, the model file, preprocessing,
//! training and windowed inference.

pub mod attention;
pub mod bilstm;
pub mod config;
pub mod data;
pub mod error;
pub mod infer;
pub mod modelfile;
pub mod network;
pub mod preprocess;
pub mod train;
