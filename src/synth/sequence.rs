//! Writing a rendered sequence to disk in the 7-Scenes layout, atomically, and a dataset folder of
//! varied rooms ([`write_rooms`]).

use std::fmt;
use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ImageBuffer, Pixel, PixelWithColorType};
use rayon::prelude::*;

use super::render::SensorNoise;
use super::rooms::room_camera;
use super::scene::Scene;
use crate::data::sequence::REGISTERED_COLOUR_MARKER;
use crate::geometry::{Intrinsics, Rigid};
use crate::progress::Progress;
use crate::rng::hash2;

/// What [`write_sequence`] renders.
#[derive(Clone, Debug)]
pub struct SynthConfig {
    pub seed: u64,
    /// Frames per sequence.
    pub frames: usize,
    /// Number of sequences (`seq-01`, `seq-02`, …), each along its own camera path.
    pub sequences: usize,
    pub width: u32,
    pub height: u32,
    pub intrinsics: Intrinsics,
    /// `None` renders clean frames.
    pub noise: Option<SensorNoise>,
    /// Scene folder name under the output directory.
    pub scene_name: String,
    /// Replace an existing scene folder instead of refusing.
    pub force: bool,
    /// Draw a progress bar on stderr.
    pub progress: bool,
    /// Render [`Scene::varied`]`(seed)` (with its exposure drift and motion blur) instead of the
    /// classic [`Scene::generate`]`(seed)`.
    pub varied: bool,
}

impl SynthConfig {
    /// One sequence of 100 noisy 640×480 frames with the 7-Scenes intrinsics, scene folder
    /// `synth-<seed>`.
    pub fn new(seed: u64) -> SynthConfig {
        SynthConfig {
            seed,
            frames: 100,
            sequences: 1,
            width: 640,
            height: 480,
            intrinsics: Intrinsics::for_size(640, 480).expect("640 px has a focal length"),
            noise: Some(SensorNoise::default()),
            scene_name: format!("synth-{seed}"),
            force: false,
            progress: false,
            varied: false,
        }
    }

    /// One sequence of 100 frames of the varied room `seed`, folder `room-<seed>`, with the
    /// room's own camera ([`room_camera`]: its resolution unless `size` is given, and its
    /// intrinsics) and sensor noise.
    pub fn room(seed: u64, size: Option<(u32, u32)>) -> SynthConfig {
        let camera = room_camera(seed, size);
        SynthConfig {
            seed,
            frames: 100,
            sequences: 1,
            width: camera.width,
            height: camera.height,
            intrinsics: camera.intrinsics,
            noise: Some(Scene::varied(seed).sensor_noise()),
            scene_name: format!("room-{seed}"),
            force: false,
            progress: false,
            varied: true,
        }
    }
}

/// Where [`write_sequence`] put its output.
#[derive(Clone, Debug)]
pub struct SynthOutput {
    /// `OUT/<scene>`, holding `camera-intrinsics.txt`.
    pub scene_dir: PathBuf,
    /// `OUT/<scene>/seq-01`, `seq-02`, …, holding the frames.
    pub sequence_dirs: Vec<PathBuf>,
    /// Frames per sequence.
    pub frames: usize,
}

#[derive(Debug)]
pub enum SynthError {
    /// A configuration value is unusable (the message says which and why).
    InvalidConfig(String),
    /// The scene folder exists and `force` is off.
    OutputExists(PathBuf),
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    Image {
        path: PathBuf,
        source: image::ImageError,
    },
}

impl fmt::Display for SynthError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SynthError::InvalidConfig(m) => write!(f, "invalid synth configuration: {m}"),
            SynthError::OutputExists(p) => {
                write!(
                    f,
                    "{}: already exists (set `force` to replace it)",
                    p.display()
                )
            }
            SynthError::Io { path, source } => write!(f, "{}: {source}", path.display()),
            SynthError::Image { path, source } => write!(f, "{}: {source}", path.display()),
        }
    }
}

impl std::error::Error for SynthError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            SynthError::Io { source, .. } => Some(source),
            SynthError::Image { source, .. } => Some(source),
            _ => None,
        }
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |source| SynthError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// A number as NumPy's `savetxt` default `%.18e` prints it (the format of the 7-Scenes files).
fn format_e18(x: f64) -> String {
    let s = format!("{x:.18e}");
    let (mantissa, exp) = s.split_once('e').expect("`e` format has an exponent");
    let exp: i32 = exp.parse().expect("`e` format exponent is an integer");
    let sign = if exp < 0 { '-' } else { '+' };
    format!("{mantissa}e{sign}{:02}", exp.abs())
}

/// Rows of a matrix in the 7-Scenes text format: space-separated `%.18e`, one line per row.
pub fn format_matrix<const C: usize>(rows: &[[f64; C]]) -> String {
    let mut out = String::new();
    for row in rows {
        let line: Vec<String> = row.iter().map(|&x| format_e18(x)).collect();
        out.push_str(&line.join(" "));
        out.push('\n');
    }
    out
}

fn write_text(path: &Path, text: &str) -> Result<(), SynthError> {
    fs::write(path, text).map_err(io_err(path))
}

fn write_png<P, C>(path: &Path, image: &ImageBuffer<P, C>) -> Result<(), SynthError>
where
    P: Pixel + PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
    C: std::ops::Deref<Target = [P::Subpixel]>,
{
    let file = fs::File::create(path).map_err(io_err(path))?;
    let mut writer = BufWriter::new(file);
    let encoder =
        PngEncoder::new_with_quality(&mut writer, CompressionType::Fast, FilterType::Adaptive);
    image
        .write_with_encoder(encoder)
        .map_err(|source| SynthError::Image {
            path: path.to_path_buf(),
            source,
        })?;
    writer.flush().map_err(io_err(path))
}

fn validate(config: &SynthConfig) -> Result<(), SynthError> {
    let bad = |m: String| Err(SynthError::InvalidConfig(m));
    if config.frames == 0 {
        return bad("frames must be at least 1".into());
    }
    if config.frames > 1_000_000 {
        return bad(format!(
            "frames = {} exceeds the 6-digit frame numbering",
            config.frames
        ));
    }
    if !(1..=99).contains(&config.sequences) {
        return bad(format!(
            "sequences = {} must be within 1..=99",
            config.sequences
        ));
    }
    if config.width == 0 || config.height == 0 || config.width > 8192 || config.height > 8192 {
        return bad(format!(
            "image size {}×{} must be within 1..=8192",
            config.width, config.height
        ));
    }
    let name = &config.scene_name;
    if name.is_empty() || name.starts_with('.') || name.contains(['/', '\\']) {
        return bad(format!("scene name {name:?} must be a plain folder name"));
    }
    Ok(())
}

/// Renders the sequence of `config` into `out_dir/<scene_name>` (see the module docs for the
/// layout) and returns where it went.
///
/// The frames are written into a hidden temporary folder beside the target and renamed into place
/// at the end, so a failure or interruption never leaves a half-written scene under the final name.
/// An existing `out_dir/<scene_name>` is an error unless `config.force` is set, in which case it is
/// replaced. `out_dir` itself is created if needed and may hold other scenes.
pub fn write_sequence(config: &SynthConfig, out_dir: &Path) -> Result<SynthOutput, SynthError> {
    validate(config)?;
    let scene_dir = out_dir.join(&config.scene_name);
    if scene_dir.exists() && !config.force {
        return Err(SynthError::OutputExists(scene_dir));
    }
    fs::create_dir_all(out_dir).map_err(io_err(out_dir))?;
    let pid = std::process::id();
    let tmp = out_dir.join(format!(".{}.partial-{pid}", config.scene_name));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
    }
    let result = render_into(config, &tmp);
    if let Err(e) = result {
        let _ = fs::remove_dir_all(&tmp);
        return Err(e);
    }
    if scene_dir.exists() {
        if !config.force {
            let _ = fs::remove_dir_all(&tmp);
            return Err(SynthError::OutputExists(scene_dir));
        }
        // Swap via a second rename so the old scene disappears only once the new one is complete.
        let old = out_dir.join(format!(".{}.old-{pid}", config.scene_name));
        fs::rename(&scene_dir, &old).map_err(io_err(&scene_dir))?;
        fs::rename(&tmp, &scene_dir).map_err(io_err(&scene_dir))?;
        fs::remove_dir_all(&old).map_err(io_err(&old))?;
    } else {
        fs::rename(&tmp, &scene_dir).map_err(io_err(&scene_dir))?;
    }
    Ok(SynthOutput {
        sequence_dirs: (0..config.sequences)
            .map(|s| scene_dir.join(sequence_name(s)))
            .collect(),
        scene_dir,
        frames: config.frames,
    })
}

/// Renders `rooms` varied rooms into `out_dir/room-<seed>` for the seeds `first_seed`,
/// `first_seed + 1`, … (wrapping), each as [`SynthConfig::room`] with the frames, sequences, noise
/// switch, `force` and `progress` of `template` (its seed, name, size and intrinsics are the
/// room's own; `size` fixes the resolution of every room). Rooms are written one after the
/// other, each atomically as [`write_sequence`] does, so an interruption leaves only whole rooms.
/// `out_dir` is then a dataset folder of scenes for `matr prepare --dataset 7scenes --no-rescale`.
pub fn write_rooms(
    template: &SynthConfig,
    rooms: usize,
    size: Option<(u32, u32)>,
    out_dir: &Path,
    mut done: impl FnMut(&SynthOutput),
) -> Result<Vec<SynthOutput>, SynthError> {
    if rooms == 0 {
        return Err(SynthError::InvalidConfig("rooms must be at least 1".into()));
    }
    let configs: Vec<SynthConfig> = (0..rooms as u64)
        .map(|i| {
            let mut c = SynthConfig::room(template.seed.wrapping_add(i), size);
            c.frames = template.frames;
            c.sequences = template.sequences;
            if template.noise.is_none() {
                c.noise = None;
            }
            c.force = template.force;
            c.progress = template.progress;
            c
        })
        .collect();
    // Every room's settings are checked, and nothing is overwritten, before the first is rendered.
    for c in &configs {
        validate(c)?;
        let dir = out_dir.join(&c.scene_name);
        if dir.exists() && !c.force {
            return Err(SynthError::OutputExists(dir));
        }
    }
    let mut outputs = Vec::with_capacity(rooms);
    for c in &configs {
        let out = write_sequence(c, out_dir)?;
        done(&out);
        outputs.push(out);
    }
    Ok(outputs)
}

/// The noise realisation of frame `frame` of sequence `sequence` of the scene of `seed`, so that
/// a frame rendered in memory (`matr demo`) equals the one `matr synth` writes.
pub fn frame_noise_seed(seed: u64, sequence: usize, frame: usize) -> u64 {
    hash2(seed ^ 0x5E75_0A15, ((sequence as u64) << 32) | frame as u64)
}

/// `seq-01` for sequence 0, as in 7-Scenes.
fn sequence_name(sequence: usize) -> String {
    format!("seq-{:02}", sequence + 1)
}

fn render_into(config: &SynthConfig, scene_dir: &Path) -> Result<(), SynthError> {
    for s in 0..config.sequences {
        let seq = scene_dir.join(sequence_name(s));
        fs::create_dir_all(&seq).map_err(io_err(&seq))?;
    }
    let k = &config.intrinsics;
    write_text(
        &scene_dir.join("camera-intrinsics.txt"),
        &format_matrix(&[
            [k.fx(), 0.0, k.cx()],
            [0.0, k.fy(), k.cy()],
            [0.0, 0.0, 1.0],
        ]),
    )?;
    let scene = if config.varied {
        Scene::varied(config.seed)
    } else {
        Scene::generate(config.seed)
    };
    // A varied room also records what was drawn: the room, its paths and the camera.
    let room = match scene.description(config.sequences) {
        Some(room) => format!(
            ", \"room\": {room}, \"camera\": {}",
            serde_json::json!({
                "width": config.width,
                "height": config.height,
                "intrinsics": k.to_array(),
                "noise": config.noise.is_some(),
            })
        ),
        None => String::new(),
    };
    write_text(
        &scene_dir.join(REGISTERED_COLOUR_MARKER),
        &format!(
            "{{\"generator\": \"matr synth\", \"seed\": {}, \"colour_registered_to_depth\": true, \
             \"sensor_noise\": {}{room}}}\n",
            config.seed,
            config.noise.is_some()
        ),
    )?;
    let paths: Vec<Vec<Rigid>> = (0..config.sequences)
        .map(|s| scene.sequence_path(s, config.frames))
        .collect();
    let jobs: Vec<(usize, usize)> = (0..config.sequences)
        .flat_map(|s| (0..config.frames).map(move |i| (s, i)))
        .collect();
    let progress = config
        .progress
        .then(|| Progress::new(config.scene_name.clone(), jobs.len()));
    jobs.par_iter().try_for_each(|&(s, i)| {
        let pose = &paths[s][i];
        let mut effects = scene.frame_effects(s, i, &paths[s]);
        if config.noise.is_none() {
            effects.blur = None; // clean frames: no sensor noise, no holes, no blur
        }
        let seed = frame_noise_seed(config.seed, s, i);
        let (rgb, depth) = scene.render_frame(
            pose,
            k,
            config.width,
            config.height,
            config.noise.as_ref(),
            &effects,
            seed,
        );
        let stem = scene_dir
            .join(sequence_name(s))
            .join(format!("frame-{i:06}"));
        write_png(&stem.with_extension("color.png"), &rgb)?;
        let depth = depth
            .as_image()
            .expect("the renderer sizes depth to the image");
        write_png(&stem.with_extension("depth.png"), &depth)?;
        write_text(
            &stem.with_extension("pose.txt"),
            &format_matrix(&pose.to_rows()),
        )?;
        if let Some(p) = &progress {
            p.tick(1);
        }
        Ok::<(), SynthError>(())
    })?;
    if let Some(p) = &progress {
        p.finish();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_print_like_numpy_savetxt() {
        // Reference strings: numpy.savetxt default fmt '%.18e' (as in the 7-Scenes pose files).
        assert_eq!(format_e18(0.9093129), "9.093128999999999795e-01");
        assert_eq!(format_e18(585.0), "5.850000000000000000e+02");
        assert_eq!(format_e18(0.0), "0.000000000000000000e+00");
        assert_eq!(format_e18(1.0), "1.000000000000000000e+00");
        assert_eq!(format_e18(-0.34045634), "-3.404563400000000239e-01");
        assert_eq!(format_e18(1.5e-120), "1.500000000000000054e-120");
    }
}
