//! `furrow init`: a fresh keypoint-net checkpoint, optionally with an ImageNet ResNet-18 encoder.

use furrow::io::{load_torchvision_encoder, save_checkpoint};
use furrow::model::KeypointNet;
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Arguments of `furrow init`.
#[derive(clap::Args, Debug)]
pub struct InitArgs {
    /// Where to write the checkpoint (safetensors).
    #[arg(long)]
    pub out: PathBuf,
    /// Encoder base width (64 is the paper's ResNet-18).
    #[arg(long, default_value_t = 64)]
    pub width: usize,
    /// Seed of PyTorch-default initialisation.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// A torchvision ResNet-18 state_dict exported to safetensors: fills the encoder.
    #[arg(long)]
    pub encoder: Option<PathBuf>,
}

/// Writes the checkpoint and says what it holds.
pub fn run(a: &InitArgs) -> Result<(), Box<dyn std::error::Error>> {
    let net = KeypointNet::new(a.width);
    let (mut params, mut bn) = net.init::<f32>(a.seed);
    let mut meta = BTreeMap::from([("seed".to_string(), a.seed.to_string())]);
    if let Some(enc) = &a.encoder {
        let n = load_torchvision_encoder(enc, &net, &mut params, &mut bn)?;
        println!("encoder: {n} tensors from {}", enc.display());
        meta.insert("encoder".into(), enc.display().to_string());
    }
    save_checkpoint(&a.out, &net, &params, &bn, &BTreeMap::new(), &meta)?;
    println!(
        "wrote {} (width {}, {} parameters)",
        a.out.display(),
        a.width,
        params.numel()
    );
    Ok(())
}
