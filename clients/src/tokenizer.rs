//! `wmunit tokenizer encode`: UniT tokens and features for batches stored in safetensors files
//! (`tokenizer report` lives in its own file).

use std::path::PathBuf;

use anyhow::{Context, bail};
use burn::tensor::{Device, Int, Tensor, TensorData};
use clap::{Args, Subcommand};
use safetensors::{Dtype, SafeTensors};
use wmunit_model::unit::dinov2::{self, Dinov2};
use wmunit_model::unit::{Presence, TokenizerInput, UnitTokenizer};

#[derive(Subcommand)]
pub enum TokenizerCommand {
    /// Encode actions (and optionally observation pairs) into UniT features and codes.
    Encode(EncodeArgs),
    /// Reconstruction, noise robustness and cross-embodiment alignment of a trained tokenizer
    /// on paired held-out episodes.
    Report(crate::tokenizer_report::ReportArgs),
}

#[derive(Args)]
pub struct EncodeArgs {
    /// Tokenizer checkpoint directory (official `config.json` + `model.safetensors`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Safetensors with `actions [B,T,A]`, `state [B,1,S]` or `[B,S]`, `embodiment_id [B]`, and
    /// optionally `pv`, `pa` [B] (default 0 and 1: the action-only route) and, where pv = 1,
    /// `imagenet_obs_images`, `imagenet_goal_images` [B,1,3,H,W].
    #[arg(long)]
    input: PathBuf,
    /// Written with `before_quant`, `quantized`, `indices` (int64) and `action_query_features`.
    #[arg(long)]
    output: PathBuf,
}

pub fn run(cmd: TokenizerCommand) -> anyhow::Result<()> {
    match cmd {
        TokenizerCommand::Encode(args) => encode(&args),
        TokenizerCommand::Report(args) => crate::tokenizer_report::run(&args),
    }
}

/// One input tensor as f32 or i64 values, whatever its stored dtype.
struct Input<'a> {
    file: SafeTensors<'a>,
    path: &'a std::path::Path,
}

impl Input<'_> {
    fn get(&self, name: &str) -> anyhow::Result<Option<(Vec<usize>, Vec<f64>)>> {
        let Ok(t) = self.file.tensor(name) else {
            return Ok(None);
        };
        let d = t.data();
        let values: Vec<f64> = match t.dtype() {
            Dtype::F32 => d
                .chunks_exact(4)
                .map(|c| f64::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]])))
                .collect(),
            Dtype::F64 => d
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
                .collect(),
            Dtype::BF16 => d
                .chunks_exact(2)
                .map(|c| {
                    f64::from(f32::from_bits(
                        u32::from(u16::from_le_bytes([c[0], c[1]])) << 16,
                    ))
                })
                .collect(),
            Dtype::I64 => d
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f64)
                .collect(),
            Dtype::I32 => d
                .chunks_exact(4)
                .map(|c| f64::from(i32::from_le_bytes([c[0], c[1], c[2], c[3]])))
                .collect(),
            Dtype::I16 => d
                .chunks_exact(2)
                .map(|c| f64::from(i16::from_le_bytes([c[0], c[1]])))
                .collect(),
            Dtype::I8 => d.iter().map(|&b| f64::from(b as i8)).collect(),
            Dtype::U8 | Dtype::BOOL => d.iter().map(|&b| f64::from(b)).collect(),
            other => bail!(
                "{}: `{name}` has dtype {other:?}; expected a float (f32, f64, bf16) or integer tensor",
                self.path.display()
            ),
        };
        if let Some(bad) = values.iter().position(|v| !v.is_finite()) {
            bail!(
                "{}: `{name}` has a non-finite value at flat index {bad}",
                self.path.display()
            );
        }
        Ok(Some((t.shape().to_vec(), values)))
    }

    fn need(&self, name: &str) -> anyhow::Result<(Vec<usize>, Vec<f64>)> {
        self.get(name)?
            .with_context(|| format!("{}: missing tensor `{name}`", self.path.display()))
    }
}

fn floats<const D: usize>(shape: &[usize], v: &[f64], device: &Device) -> Tensor<D> {
    let v: Vec<f32> = v.iter().map(|&x| x as f32).collect();
    Tensor::from_data(TensorData::new(v, shape.to_vec()), device)
}

fn encode(args: &EncodeArgs) -> anyhow::Result<()> {
    let device = Device::flex();
    let (model, _) = UnitTokenizer::load(&args.checkpoint, &device)?;
    let bytes = std::fs::read(&args.input)
        .with_context(|| format!("cannot read {}", args.input.display()))?;
    let file = SafeTensors::deserialize(&bytes)
        .with_context(|| format!("{}: not a safetensors file", args.input.display()))?;
    let input = Input {
        file,
        path: &args.input,
    };
    let (ashape, actions) = input.need("actions")?;
    if ashape.len() != 3 {
        bail!("`actions`: expected [B, T, A], got {ashape:?}");
    }
    let b = ashape[0];
    let (mut sshape, state) = input.need("state")?;
    if sshape.len() == 2 {
        sshape.insert(1, 1);
    }
    if sshape.len() != 3 || sshape[0] != b || sshape[1] != 1 {
        bail!("`state`: expected [{b}, 1, S] or [{b}, S], got {sshape:?}");
    }
    let (ishape, ids) = input.need("embodiment_id")?;
    if ishape != [b] {
        bail!("`embodiment_id`: expected [{b}], got {ishape:?}");
    }
    let flags = |name: &str, default: f32| -> anyhow::Result<Vec<f32>> {
        match input.get(name)? {
            None => Ok(vec![default; b]),
            Some((s, v)) if s == [b] => Ok(v.iter().map(|&x| x as f32).collect()),
            Some((s, _)) => bail!("`{name}`: expected [{b}], got {s:?}"),
        }
    };
    let presence = Presence {
        pv: flags("pv", 0.0)?,
        pa: flags("pa", 1.0)?,
    };
    let (obs_features, goal_features) = if presence.needs_visual() {
        let backbone: Dinov2 = dinov2::from_checkpoint(&args.checkpoint, &device)?;
        let image = |name: &str| -> anyhow::Result<Tensor<3>> {
            let (s, v) = input
                .need(name)
                .context("pv = 1 rows need both observation images")?;
            if s.len() != 5 || s[0] != b || s[1] != 1 || s[2] != 3 {
                bail!("`{name}`: expected [{b}, 1, 3, H, W], got {s:?}");
            }
            Ok(backbone.forward(floats::<4>(&[b, 3, s[3], s[4]], &v, &device)))
        };
        (
            Some(image("imagenet_obs_images")?),
            Some(image("imagenet_goal_images")?),
        )
    } else {
        (None, None)
    };
    let ids: Vec<i64> = ids.iter().map(|&x| x as i64).collect();
    let batch = TokenizerInput {
        actions: floats(&ashape, &actions, &device),
        state: floats(&sshape, &state, &device),
        embodiment_id: Tensor::<1, Int>::from_ints(ids.as_slice(), &device),
        presence,
        obs_features,
        goal_features,
    };
    let out = model.tokenize(&batch)?;
    let f32s = |t: Tensor<3>| -> anyhow::Result<(Vec<usize>, Vec<u8>)> {
        let dims = t.dims().to_vec();
        let v = t
            .into_data()
            .try_into_vec_as::<f32>()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        Ok((dims, v.iter().flat_map(|x| x.to_le_bytes()).collect()))
    };
    let idx_dims = out.quantized.indices.dims().to_vec();
    let idx: Vec<u8> = out
        .quantized
        .indices
        .into_data()
        .try_into_vec_as::<i64>()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?
        .iter()
        .flat_map(|x| x.to_le_bytes())
        .collect();
    let tensors = [
        ("before_quant", f32s(out.before_quant)?, Dtype::F32),
        ("quantized", f32s(out.quantized.quantized)?, Dtype::F32),
        ("indices", (idx_dims, idx), Dtype::I64),
        (
            "action_query_features",
            f32s(out.action.action_tokens)?,
            Dtype::F32,
        ),
    ];
    let views = tensors
        .iter()
        .map(|(n, (s, d), dt)| {
            Ok((
                n.to_string(),
                safetensors::tensor::TensorView::new(*dt, s.clone(), d)?,
            ))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let serialized = safetensors::serialize(views, None)?;
    crate::write_atomic(&args.output, &serialized)?;
    println!("wrote {} ({b} rows)", args.output.display());
    Ok(())
}
