//! Rendered views: the image type, antialiasing's downsampling, PNG and contact sheets.

use crate::SimError;

/// One rendered view: `height x width x 3` RGB bytes, row-major, top row first.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub camera: String,
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
    /// With [`crate::Renderer::set_depth`]: `height x width` distances along the camera's view
    /// axis, metres; 0 where nothing was drawn.
    pub depth: Option<Vec<f32>>,
}

/// Averages `f x f` blocks of colour; depth keeps each block's first sample.
pub(super) fn downsample(image: Image, f: u32) -> Image {
    if f == 1 {
        return image;
    }
    let (w, h) = (image.width / f, image.height / f);
    let src_w = image.width as usize;
    let mut rgb = vec![0u8; (w * h * 3) as usize];
    for y in 0..h as usize {
        for x in 0..w as usize {
            for c in 0..3 {
                let mut sum = 0u32;
                for dy in 0..f as usize {
                    for dx in 0..f as usize {
                        sum += image.rgb
                            [((y * f as usize + dy) * src_w + x * f as usize + dx) * 3 + c]
                            as u32;
                    }
                }
                rgb[(y * w as usize + x) * 3 + c] = ((sum + f * f / 2) / (f * f)) as u8;
            }
        }
    }
    let depth = image.depth.map(|d| {
        (0..h as usize)
            .flat_map(|y| (0..w as usize).map(move |x| (y, x)))
            .map(|(y, x)| d[y * f as usize * src_w + x * f as usize])
            .collect()
    });
    Image {
        camera: image.camera,
        width: w,
        height: h,
        rgb,
        depth,
    }
}

impl Image {
    /// Writes the image as an RGB PNG.
    pub fn write_png(&self, path: &std::path::Path) -> Result<(), SimError> {
        let io = |e: String| SimError::Render(format!("writing {}: {e}", path.display()));
        let file = std::fs::File::create(path).map_err(|e| io(e.to_string()))?;
        let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), self.width, self.height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header().map_err(|e| io(e.to_string()))?;
        writer
            .write_image_data(&self.rgb)
            .map_err(|e| io(e.to_string()))
    }
}

/// The views side by side, in the order given, with a 2-pixel white gap.
pub fn contact_sheet(images: &[Image]) -> Image {
    let gap = 2;
    let height = images.iter().map(|i| i.height).max().unwrap_or(0);
    let width =
        images.iter().map(|i| i.width).sum::<u32>() + gap * images.len().saturating_sub(1) as u32;
    let mut rgb = vec![255u8; (width * height * 3) as usize];
    let mut x0 = 0;
    for image in images {
        for row in 0..image.height {
            let src = (row * image.width * 3) as usize;
            let dst = ((row * width + x0) * 3) as usize;
            rgb[dst..dst + (image.width * 3) as usize]
                .copy_from_slice(&image.rgb[src..src + (image.width * 3) as usize]);
        }
        x0 += image.width + gap;
    }
    let camera = images
        .iter()
        .map(|i| i.camera.as_str())
        .collect::<Vec<_>>()
        .join(" | ");
    Image {
        camera,
        width,
        height,
        rgb,
        depth: None,
    }
}
