//! Procedural indoor RGB-D scenes rendered into the 7-Scenes layout (`matr synth`).
//!
//! The project's own data: test fixtures, the scene of `matr demo`, and extra training data.
//! Everything is a pure function of a seed (same seed, same bits).
//!
//! - [`Scene::generate`]`(seed)` builds a room (~4 × 5 × 2.7 m: four walls, floor, ceiling) with a
//!   table, objects on it, chairs, cabinets, shelves with books, sideboards, bins, lamps and posters:
//!   yawed boxes and vertical cylinders, each with its own procedural texture (see [`texture`]).
//! - [`Scene::camera_path`]`(frames)` is a smooth 30 Hz-like trajectory circling the table
//!   ([`Scene::sequence_path`] gives further, different ones for more sequences).
//! - [`Scene::render`]`(&camera_to_world, &intrinsics, w, h)` ray-casts colour (Lambert shading from
//!   one point light plus ambient) and depth along the optical axis (Z, not ray length) in mm;
//!   [`Scene::render_noisy`] adds Kinect-like noise and holes ([`SensorNoise`]).
//! - [`Scene::varied`]`(seed)` draws a room from a much wider domain (sizes and shapes, layouts,
//!   plain and repetitive textures, lighting, exposure drift, motion blur, sensor noise, and per
//!   sequence a walk, a rotation in place or close-range views; see `rooms.rs`), recorded with
//!   its own [`room_camera`] (resolution and focal length): the training data of
//!   `matr synth --rooms N`, written by [`write_rooms`] as `OUT/room-<seed>/seq-NN/…`.
//! - [`write_sequence`]`(&config, out_dir)` writes one or more sequences of a scene:
//!
//! ```text
//! OUT/<scene>/camera-intrinsics.txt           3×3 K (colour and depth share it: use --no-rescale)
//! OUT/<scene>/synth.json                      {"generator", "seed", "colour_registered_to_depth",
//!                                             "sensor_noise"} (+ "room", "camera" for a varied
//!                                             room): `matr prepare` refuses the 585/525 zoom when
//!                                             it is there and holds a noise-free scene to 5 mm
//! OUT/<scene>/seq-NN/frame-XXXXXX.color.png   8-bit RGB
//! OUT/<scene>/seq-NN/frame-XXXXXX.depth.png   16-bit, mm along the optical axis, 0 = invalid
//! OUT/<scene>/seq-NN/frame-XXXXXX.pose.txt    4×4 camera-to-world, row-major, metres
//!                                             (NumPy `%.18e`, like the 7-Scenes files)
//! ```
//!
//! Camera convention: OpenCV (x right, y down, z forward); col = fx·X/Z + cx, row = fy·Y/Z + cy,
//! and pixel (row, col) samples the ray through exactly that image point. World: z up, metres.
//!
//! ```no_run
//! use matr::geometry::Intrinsics;
//! use matr::synth::Scene;
//! let scene = Scene::generate(42);
//! let poses = scene.camera_path(100);
//! let k = Intrinsics::for_size(640, 480).unwrap();
//! let (rgb, depth) = scene.render(&poses[0], &k, 640, 480);
//! assert_eq!((depth.width as u32, depth.height as u32), rgb.dimensions());
//! ```

mod render;
mod rooms;
mod scene;
mod sequence;
pub mod shapes;
pub mod texture;

pub use render::{Blur, FrameEffects, SensorNoise};
pub use rooms::{room_camera, PathKind, RoomCamera};
pub use scene::Scene;
pub use sequence::{
    format_matrix, frame_noise_seed, write_rooms, write_sequence, SynthConfig, SynthError,
    SynthOutput,
};
