//! `furrow init`: a fresh keypoint-net checkpoint, optionally with an ImageNet ResNet-18 encoder.

use furrow::io::{load_torchvision_encoder, save_checkpoint};
use furrow::model::KeypointNet;
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Arguments of `furrow init`.
#[derive(clap::Args, Debug)]
pub struct InitArgs {
    /// Where to write the checkpoint (safetensors): a new file, or with --force one furrow
    /// wrote.
    #[arg(long)]
    pub out: PathBuf,
    /// Replace an existing --out file, if furrow wrote it (a regular, writable checkpoint).
    #[arg(long)]
    pub force: bool,
    /// Encoder base width, 1 to 512 (64 is the paper's ResNet-18).
    #[arg(long, default_value_t = 64, value_parser = super::checks::int_in(1usize, furrow::model::MAX_WIDTH))]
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
    use furrow::io::output::{check_replace, is_furrow_checkpoint};
    let at = |e: &dyn std::fmt::Display| super::checks::at("--out", &a.out, e);
    check_replace(&a.out, a.force, is_furrow_checkpoint).map_err(|e| at(&e))?;
    let net = KeypointNet::try_new(a.width)?;
    let (mut params, mut bn) = net.try_init::<f32>(a.seed)?;
    let mut meta = BTreeMap::from([("seed".to_string(), a.seed.to_string())]);
    if let Some(enc) = &a.encoder {
        let n = load_torchvision_encoder(enc, &net, &mut params, &mut bn)?;
        println!("encoder: {n} tensors from {}", enc.display());
        meta.insert("encoder".into(), enc.display().to_string());
    }
    // Checked again just before the write: the encoder may have taken a while.
    check_replace(&a.out, a.force, is_furrow_checkpoint).map_err(|e| at(&e))?;
    save_checkpoint(&a.out, &net, &params, &bn, &BTreeMap::new(), &meta)?;
    println!(
        "wrote {} (width {}, {} parameters)",
        a.out.display(),
        a.width,
        params.numel()
    );
    Ok(())
}
