//! Writing image-only demos (imported multi-view video) into a demo store from Python:
//! `create_image_dataset` writes the manifest, `ImageDemoWriter` one demo, a step at a time.

use std::path::PathBuf;

use clfd_data::{Dataset, DemoMetadata, DemoWriter, ImageEncoding, Manifest, StepRecord};
use numpy::{PyReadonlyArray4, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::errors::{invalid_input, Error};

/// Writes (or checks) the manifest of an image-only data set of `demos` demos, split
/// `(train, val, test)` in that order of demo indexes.
#[pyfunction]
#[pyo3(signature = (out, *, cameras, width, height, demos, splits, fps, source, png = false))]
#[allow(clippy::too_many_arguments)]
fn create_image_dataset(
    out: PathBuf,
    cameras: Vec<String>,
    width: u32,
    height: u32,
    demos: usize,
    splits: (usize, usize, usize),
    fps: f32,
    source: String,
    png: bool,
) -> PyResult<()> {
    if splits.0 + splits.1 + splits.2 != demos {
        return Err(invalid_input(format!(
            "splits {splits:?} do not add up to {demos} demos"
        )));
    }
    if !(fps > 0.0 && fps.is_finite()) {
        return Err(invalid_input(format!("fps must be positive, got {fps}")));
    }
    let encoding = if png {
        ImageEncoding::Png
    } else {
        ImageEncoding::Raw
    };
    let manifest = Manifest::new(
        cameras,
        width,
        height,
        encoding,
        fps,
        demos,
        [splits.0, splits.1, splits.2],
        0,
        &source,
    );
    Dataset::create(&out, &manifest).map_err(Error::from)?;
    Ok(())
}

/// One image-only demo being written; `finish` renames it into place (a demo left
/// unfinished, e.g. by a crash, is never visible to readers).
#[pyclass(module = "clfd._native")]
pub struct ImageDemoWriter {
    writer: Option<DemoWriter>,
    index: usize,
    cameras: Vec<String>,
    width: u32,
    height: u32,
    encoding: ImageEncoding,
    fps: f32,
}

#[pymethods]
impl ImageDemoWriter {
    /// Starts demo `index` of the data set at `out` (its manifest gives cameras and size).
    #[new]
    fn new(out: PathBuf, index: usize) -> PyResult<Self> {
        let dataset_manifest = read_manifest(&out)?;
        let path = Dataset::demo_path(&out, index);
        let writer = DemoWriter::create(
            &path,
            &dataset_manifest.cameras,
            dataset_manifest.width,
            dataset_manifest.height,
            dataset_manifest.image_encoding,
            false,
        )
        .map_err(Error::from)?;
        Ok(Self {
            writer: Some(writer),
            index,
            cameras: dataset_manifest.cameras,
            width: dataset_manifest.width,
            height: dataset_manifest.height,
            encoding: dataset_manifest.image_encoding,
            fps: dataset_manifest.control_hz,
        })
    }

    /// Appends one synchronized step: `C x H x W x 3` uint8 images in the manifest's camera
    /// order.
    fn write_step(&mut self, py: Python<'_>, images: PyReadonlyArray4<'_, u8>) -> PyResult<()> {
        let shape = images.shape().to_vec();
        let expected = [
            self.cameras.len(),
            self.height as usize,
            self.width as usize,
            3,
        ];
        if shape != expected {
            return Err(invalid_input(format!(
                "images: expected shape {expected:?} (cameras {:?}), got {shape:?}",
                self.cameras
            )));
        }
        let pixels = images
            .as_slice()
            .map_err(|_| invalid_input("images: expected a C-contiguous uint8 array"))?;
        let per_camera = self.height as usize * self.width as usize * 3;
        let views: Vec<&[u8]> = pixels.chunks(per_camera).collect();
        let writer = self
            .writer
            .as_mut()
            .ok_or_else(|| invalid_input("the demo is already finished"))?;
        let step = writer.steps() as u32;
        let time_ns = (f64::from(step) / f64::from(self.fps) * 1e9) as u64;
        py.detach(|| {
            writer.write_step(&StepRecord {
                step,
                time_ns,
                images: &views,
                robot: None,
                frames: &[],
            })
        })
        .map_err(Error::from)?;
        Ok(())
    }

    /// Steps written so far.
    fn steps(&self) -> usize {
        self.writer.as_ref().map_or(0, DemoWriter::steps)
    }

    /// Writes the metadata, syncs and renames the file into place; returns its path.
    fn finish(&mut self, split: &str) -> PyResult<PathBuf> {
        let writer = self
            .writer
            .take()
            .ok_or_else(|| invalid_input("the demo is already finished"))?;
        let metadata = DemoMetadata {
            format_version: clfd_data::FORMAT_VERSION,
            index: self.index,
            seed: 0,
            split: split.into(),
            success: true,
            cameras: self.cameras.clone(),
            width: self.width,
            height: self.height,
            image_encoding: self.encoding,
            steps: writer.steps(),
            stage_boundary: None,
            control_hz: self.fps,
            has_robot_state: false,
            software: format!("clfd {}", env!("CARGO_PKG_VERSION")),
            time_origin_ns: 0,
        };
        Ok(writer.finish(&metadata).map_err(Error::from)?)
    }
}

fn read_manifest(dir: &std::path::Path) -> PyResult<Manifest> {
    let path = dir.join("manifest.json");
    let text = std::fs::read_to_string(&path).map_err(|e| {
        Error::from(clfd_data::DataError::Io {
            path: path.clone(),
            source: e,
        })
    })?;
    serde_json::from_str(&text).map_err(|e| invalid_input(format!("{}: {e}", path.display())))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(create_image_dataset, m)?)?;
    m.add_class::<ImageDemoWriter>()
}
