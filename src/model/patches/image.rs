//! Image patches of the three pyramid levels (docs/method/06-patches.md §6.3): fixed blocks of
//! the input, each holding its even rows and columns.

use super::{PatchError, NUM_LEVELS};
use crate::geometry::BackProjection;
use crate::model::preset::Preset;

/// One pyramid level of image patches (§6.3).
#[derive(Debug, Clone, PartialEq)]
pub struct PatchLevel {
    /// (rows, cols) of patches.
    pub grid: [usize; 2],
    /// Block size in pixels (bh, bw) = (H/rows, W/cols).
    pub block: [usize; 2],
    /// Index of this level's first image node.
    pub node_offset: usize,
    /// Members per patch: (bh/2)·(bw/2).
    pub patch_size: usize,
    /// Flat pixel indices, `grid[0]·grid[1] × patch_size`, row-major over patches; patch (i, j)
    /// holds pixels (i·bh + 2a, j·bw + 2b), a-major then b: the even rows and columns.
    pub members: Vec<u32>,
}

impl PatchLevel {
    pub fn num_patches(&self) -> usize {
        self.grid[0] * self.grid[1]
    }

    /// The flat pixel indices of local patch `patch`.
    pub fn patch(&self, patch: usize) -> &[u32] {
        &self.members[patch * self.patch_size..(patch + 1) * self.patch_size]
    }
}

/// Image patches of the three levels for an H×W image and coarse grid (gh, gw).
#[derive(Debug, Clone, PartialEq)]
pub struct ImagePatches {
    pub height: usize,
    pub width: usize,
    /// Finest first: grids (gh, gw), (gh/2, gw/2), (gh/4, gw/4).
    pub levels: [PatchLevel; NUM_LEVELS],
}

impl ImagePatches {
    /// Needs gh, gw multiples of 4 that divide H, W with even finest blocks (so every level's
    /// block has even sides), as the preset validation also demands.
    pub fn new(height: usize, width: usize, grid: [usize; 2]) -> Result<Self, PatchError> {
        let bad = |problem| PatchError::BadGrid {
            height,
            width,
            grid,
            problem,
        };
        let [gh, gw] = grid;
        if gh == 0 || gw == 0 || gh % 4 != 0 || gw % 4 != 0 {
            return Err(bad(
                "the grid must be positive multiples of 4 (two halvings)",
            ));
        }
        if height % gh != 0 || width % gw != 0 {
            return Err(bad("the grid must divide the image"));
        }
        if (height / gh) % 2 != 0 || (width / gw) % 2 != 0 {
            return Err(bad(
                "the finest blocks must have even sides (even rows/cols are sampled)",
            ));
        }
        if height * width > u32::MAX as usize {
            return Err(bad("more pixels than a u32 index can address"));
        }
        let mut offset = 0;
        let levels = std::array::from_fn(|l| {
            let g = [gh >> l, gw >> l];
            let block = [height / g[0], width / g[1]];
            let (half_h, half_w) = (block[0] / 2, block[1] / 2);
            let mut members = Vec::with_capacity(g[0] * g[1] * half_h * half_w);
            for i in 0..g[0] {
                for j in 0..g[1] {
                    for a in 0..half_h {
                        for b in 0..half_w {
                            let (row, col) = (i * block[0] + 2 * a, j * block[1] + 2 * b);
                            members.push((row * width + col) as u32);
                        }
                    }
                }
            }
            let level = PatchLevel {
                grid: g,
                block,
                node_offset: offset,
                patch_size: half_h * half_w,
                members,
            };
            offset += g[0] * g[1];
            level
        });
        Ok(ImagePatches {
            height,
            width,
            levels,
        })
    }

    /// The patches of a preset's input size and coarse grid.
    pub fn for_preset(preset: &Preset) -> Result<Self, PatchError> {
        Self::new(
            preset.image.height,
            preset.image.width,
            preset.image.coarse_grid,
        )
    }

    /// Image nodes over the three levels (1008 for a 24×32 grid).
    pub fn num_nodes(&self) -> usize {
        self.levels.iter().map(PatchLevel::num_patches).sum()
    }

    /// (level, local patch index) of image node `node`, None beyond the last level.
    pub fn locate(&self, node: usize) -> Option<(usize, usize)> {
        self.levels.iter().enumerate().find_map(|(l, level)| {
            let local = node.checked_sub(level.node_offset)?;
            (local < level.num_patches()).then_some((l, local))
        })
    }

    /// Flat pixel indices of image node `node` (None beyond the last node).
    pub fn members(&self, node: usize) -> Option<&[u32]> {
        let (l, local) = self.locate(node)?;
        Some(self.levels[l].patch(local))
    }

    /// Every pixel a patch holds, flat and ascending: the even rows and columns (each level's
    /// members are these pixels, grouped differently). Fine features are computed for these.
    pub fn sampled_pixels(&self) -> Vec<u32> {
        (0..self.height)
            .step_by(2)
            .flat_map(|row| {
                (0..self.width)
                    .step_by(2)
                    .map(move |col| row * self.width + col)
            })
            .map(|p| p as u32)
            .collect()
    }

    /// The position of flat pixel `pixel` in [`ImagePatches::sampled_pixels`]; None for a pixel
    /// no patch holds (an odd row or column, or beyond the image).
    pub fn sample_index(&self, pixel: u32) -> Option<usize> {
        let (row, col) = (pixel as usize / self.width, pixel as usize % self.width);
        (row < self.height && row % 2 == 0 && col % 2 == 0)
            .then(|| (row / 2) * (self.width / 2) + col / 2)
    }

    /// Validity of every image node for coarse matching (docs/method/07-coarse-matching.md §7.1):
    /// with the query's depth map, a patch is valid iff a member has depth, as in the reference
    /// evaluation; without one, every node is valid (a deployment choice: the reference always
    /// has the depth).
    pub fn node_validity(&self, depth: Option<&BackProjection>) -> Result<Vec<bool>, PatchError> {
        let Some(depth) = depth else {
            return Ok(vec![true; self.num_nodes()]);
        };
        self.check_depth(depth)?;
        Ok(self
            .levels
            .iter()
            .flat_map(|level| {
                level
                    .members
                    .chunks_exact(level.patch_size)
                    .map(|m| m.iter().any(|&p| depth.valid[p as usize]))
            })
            .collect())
    }

    pub(super) fn check_depth(&self, depth: &BackProjection) -> Result<(), PatchError> {
        let expected = self.height * self.width;
        for (what, found) in [
            ("back-projected pixels", depth.points.len()),
            ("depth validity mask", depth.valid.len()),
            ("back-projection width × height", depth.width * depth.height),
        ] {
            if found != expected {
                return Err(PatchError::Mismatch {
                    what,
                    expected,
                    found,
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::patches::OverlapRadii;

    #[test]
    fn patches_sample_even_pixels_level_by_level() {
        let preset = Preset::load("paper-7scenes").unwrap();
        let p = ImagePatches::for_preset(&preset).unwrap();
        assert_eq!(p.num_nodes(), 1008);
        let radii = OverlapRadii::for_preset(&preset);
        assert_eq!((radii.radius_3d, radii.radius_2d), (0.0375, 8.0));
        let sizes: Vec<_> = p.levels.iter().map(|l| l.patch_size).collect();
        assert_eq!(sizes, [100, 400, 1600]);
        let offsets: Vec<_> = p.levels.iter().map(|l| l.node_offset).collect();
        assert_eq!(offsets, [0, 768, 960]);
        // Node 768 + 16 + 1 = level 1, patch (1, 1): block 40×40 from (40, 40).
        let m = p.members(768 + 17).unwrap();
        assert_eq!(m[0], 40 * 640 + 40);
        assert_eq!(m[1], 40 * 640 + 42);
        assert_eq!(m[20], 42 * 640 + 40);
        assert_eq!(p.locate(1007), Some((2, 47)));
        assert_eq!(p.locate(1008), None);
        for bad in [[24, 30], [36, 32], [96, 32]] {
            let e = ImagePatches::new(480, 640, bad).err();
            assert!(matches!(e, Some(PatchError::BadGrid { .. })), "{bad:?}");
        }
    }

    #[test]
    fn sampled_pixels_are_every_levels_members() {
        let p = ImagePatches::new(48, 64, [8, 8]).unwrap();
        let sampled = p.sampled_pixels();
        assert_eq!(sampled.len(), 24 * 32);
        for level in &p.levels {
            let mut members = level.members.clone();
            members.sort_unstable();
            assert_eq!(members, sampled, "grid {:?}", level.grid);
        }
        for (i, &px) in sampled.iter().enumerate() {
            assert_eq!(p.sample_index(px), Some(i));
        }
        for odd in [1, 64, 65, 64 * 3 + 2, 48 * 64] {
            assert_eq!(p.sample_index(odd), None, "pixel {odd}");
        }
    }
}
