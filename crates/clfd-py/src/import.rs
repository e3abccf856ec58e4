//! Writing image-only demos (imported multi-view video) into a demo store from Python:
//! `create_image_dataset` writes the manifest, `ImageDemoWriter` one demo, a step at a time.

use std::path::PathBuf;

use clfd_data::{DemoMetadata, DemoStore, DemoWriter, ImageEncoding, Manifest, StepRecord};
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
    let encoding = if png {
        ImageEncoding::Png
    } else {
        ImageEncoding::Raw
    };
    let splits = [splits.0, splits.1, splits.2];
    let manifest = Manifest::for_images(cameras, width, height, encoding, fps, splits, &source)
        .map_err(Error::from)?;
    DemoStore::create(&out, &manifest).map_err(Error::from)?;
    Ok(())
}

/// One image-only demo being written; `finish` renames it into place (a demo left
/// unfinished, e.g. by a crash, is never visible to readers).
#[pyclass(module = "clfd._native")]
pub struct ImageDemoWriter {
    writer: Option<DemoWriter>,
    index: usize,
    manifest: Manifest,
}

#[pymethods]
impl ImageDemoWriter {
    /// Starts demo `index` of the data set at `out` (its manifest gives cameras and size).
    #[new]
    fn new(out: PathBuf, index: usize) -> PyResult<Self> {
        let manifest = DemoStore::read_manifest(&out).map_err(Error::from)?;
        let writer = DemoWriter::for_demo(&out, &manifest, index, false).map_err(Error::from)?;
        Ok(Self {
            writer: Some(writer),
            index,
            manifest,
        })
    }

    /// Appends one synchronized step: `C x H x W x 3` uint8 images in the manifest's camera
    /// order.
    fn write_step(&mut self, py: Python<'_>, images: PyReadonlyArray4<'_, u8>) -> PyResult<()> {
        let m = &self.manifest;
        let shape = images.shape().to_vec();
        let expected = [m.cameras.len(), m.height as usize, m.width as usize, 3];
        if shape != expected {
            return Err(invalid_input(format!(
                "images: expected shape {expected:?} (cameras {:?}), got {shape:?}",
                m.cameras
            )));
        }
        let pixels = images
            .as_slice()
            .map_err(|_| invalid_input("images: expected a C-contiguous uint8 array"))?;
        let views: Vec<&[u8]> = pixels
            .chunks(m.height as usize * m.width as usize * 3)
            .collect();
        let writer = self
            .writer
            .as_mut()
            .ok_or_else(|| invalid_input("the demo is already finished"))?;
        let step = writer.steps() as u32;
        let time_ns = (f64::from(step) / f64::from(m.control_hz) * 1e9) as u64;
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
            split: split.into(),
            ..DemoMetadata::new(&self.manifest, self.index, writer.steps())
        };
        Ok(writer.finish(&metadata).map_err(Error::from)?)
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(create_image_dataset, m)?)?;
    m.add_class::<ImageDemoWriter>()
}
