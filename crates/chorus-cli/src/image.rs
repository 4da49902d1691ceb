//! `env render`: encodes the environments' software frames as PNG (one state) or animated GIF
//! (an episode, one frame per step, starting with the initial state).

use crate::episode::Episode;
use crate::{EnvSelect, EpisodeArgs};
use anyhow::{bail, Context, Result};
use chorus_env::Frame;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

#[derive(PartialEq)]
enum Format {
    Png,
    Gif,
}

fn format_of(out: &Path) -> Result<Format> {
    match out
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .as_deref()
    {
        Some("png") => Ok(Format::Png),
        Some("gif") => Ok(Format::Gif),
        _ => bail!(
            "output '{}' must end in .png (one frame) or .gif (an episode)",
            out.display()
        ),
    }
}

fn create(out: &Path) -> Result<BufWriter<File>> {
    Ok(BufWriter::new(File::create(out).with_context(|| {
        format!("cannot create '{}'", out.display())
    })?))
}

/// Writes one frame as an 8-bit RGB PNG.
pub fn write_png(frame: &Frame, out: &Path) -> Result<()> {
    let mut enc = png::Encoder::new(create(out)?, frame.width, frame.height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().context("writing the PNG header")?;
    w.write_image_data(&frame.rgb)
        .context("writing the PNG data")?;
    w.finish().context("finishing the PNG")?;
    Ok(())
}

/// Writes frames as a looping GIF, `delay_ms` per frame.
pub fn write_gif(frames: &[Frame], out: &Path, delay_ms: u32) -> Result<()> {
    let first = frames.first().context("no frames to write")?;
    let (w, h) = (first.width, first.height);
    if w > u16::MAX as u32 || h > u16::MAX as u32 {
        bail!("frame {w}x{h} is too large for a GIF");
    }
    let mut enc = gif::Encoder::new(create(out)?, w as u16, h as u16, &[])
        .context("writing the GIF header")?;
    enc.set_repeat(gif::Repeat::Infinite)?;
    for (k, f) in frames.iter().enumerate() {
        if f.width != w || f.height != h {
            bail!(
                "frame {k} is {}x{}, the first frame {w}x{h}",
                f.width,
                f.height
            );
        }
        let mut g = gif::Frame::from_rgb_speed(w as u16, h as u16, &f.rgb, 10);
        g.delay = (delay_ms / 10).clamp(1, u16::MAX as u32) as u16;
        enc.write_frame(&g).context("writing a GIF frame")?;
    }
    Ok(())
}

/// The caption under a frame: step, reward, return and end flag, then each agent's oracle
/// sentence where the task has a language.
fn caption(ep: &Episode, team: f32, ret: f64, flag: &str) -> Vec<String> {
    let mut lines = vec![format!("T {}  R {team:.2}  RET {ret:.2}{flag}", ep.t)];
    if let Some(m) = ep.messages() {
        for (i, s) in m.iter().enumerate() {
            lines.push(format!("A{i}: {s}"));
        }
    }
    lines
}

fn framed(ep: &Episode, team: f32, ret: f64, flag: &str, captions: bool) -> Frame {
    let f = ep.env.render();
    if !captions {
        return f;
    }
    let scale = if f.width >= 360 { 2 } else { 1 };
    f.with_caption(&caption(ep, team, ret, flag), scale)
}

/// `chorus env render`.
pub fn render(
    select: &EnvSelect,
    args: &EpisodeArgs,
    scripted: Option<&Path>,
    out: &Path,
    delay_ms: u32,
    captions: bool,
) -> Result<()> {
    let fmt = format_of(out)?;
    let default_steps = if fmt == Format::Png { Some(0) } else { None };
    let mut ep = Episode::start(select, args, scripted, default_steps)?;
    let mut frames = Vec::new();
    if fmt == Format::Gif {
        frames.push(framed(&ep, 0.0, 0.0, "", captions));
    }
    let (mut team, mut ret, mut flag) = (0.0f32, 0.0f64, "");
    while let Some(s) = ep.next()? {
        team = s.outcome.team_reward;
        ret += team as f64;
        flag = if s.outcome.terminated {
            "  TERMINATED"
        } else if s.outcome.truncated {
            "  TRUNCATED"
        } else {
            ""
        };
        if fmt == Format::Gif {
            frames.push(framed(&ep, team, ret, flag, captions));
        }
    }
    match fmt {
        Format::Png => write_png(&framed(&ep, team, ret, flag, captions), out)?,
        Format::Gif => write_gif(&frames, out, delay_ms)?,
    }
    err_out!(
        "{}: {} step(s) drawn to {}",
        ep.env.spec().name,
        ep.t,
        out.display()
    );
    Ok(())
}
