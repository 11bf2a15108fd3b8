//! Image folders: `ROOT/{train,test}/<class>/*.{png,jpg,jpeg}`, decoded on all cores.

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::error::{DataError, Result};
use crate::{ImageSet, Split};

fn is_image(p: &Path) -> bool {
    matches!(
        p.extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref(),
        Some("png" | "jpg" | "jpeg")
    )
}

fn sorted_entries(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?;
    let mut v = Vec::new();
    for e in rd {
        let e = e.map_err(|e| DataError::io(dir, e))?;
        v.push((e.file_name(), e.path()));
    }
    // By name: the order of the paths (all in `dir`), without comparing their components
    // (which took 0.3 s for CIFAR-10's 60,000 files).
    v.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(v.into_iter().map(|(_, p)| p).collect())
}

/// The sorted class folder names under `dir`.
pub fn class_names(dir: &Path) -> Result<Vec<String>> {
    let mut names = Vec::new();
    for p in sorted_entries(dir)?.into_iter().filter(|p| p.is_dir()) {
        // A class is named in checkpoints and predictions: a name that is not UTF-8 is
        // refused rather than skipped (its images would vanish from the set).
        match p.file_name().and_then(|n| n.to_str()) {
            Some(n) => names.push(n.to_string()),
            None => {
                return Err(DataError::format(
                    &p,
                    "class folder name is not valid UTF-8: rename it",
                ))
            }
        }
    }
    if names.is_empty() {
        return Err(DataError::format(dir, "no class folders"));
    }
    Ok(names)
}

/// Decodes one image file into CHW bytes with `channels` (1 or 3) channels.
pub fn decode(path: &Path, channels: usize) -> Result<(usize, usize, Vec<u8>)> {
    decode_converting(path, channels).map(|(h, w, v, _)| (h, w, v))
}

/// [`decode`], also returning the file's own channel count when it differed from `channels`
/// (a colour image converted to grey, or grey or RGBA to RGB).
pub fn decode_converting(
    path: &Path,
    channels: usize,
) -> Result<(usize, usize, Vec<u8>, Option<usize>)> {
    if channels != 1 && channels != 3 {
        return Err(DataError::Config {
            field: "channels",
            reason: format!("images are decoded to 1 (grey) or 3 (RGB) channels, not {channels}"),
        });
    }
    let img =
        image::open(path).map_err(|e| DataError::format(path, format!("does not decode: {e}")))?;
    let own = img.color().channel_count() as usize;
    let converted = (own != channels).then_some(own);
    let (h, w, chw) = to_chw(img, channels);
    Ok((h, w, chw, converted))
}

/// An image as CHW bytes with `channels` (1: luma, 3: RGB) channels.
fn to_chw(img: image::DynamicImage, channels: usize) -> (usize, usize, Vec<u8>) {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let hwc: Vec<u8> = if channels == 1 {
        img.into_luma8().into_raw()
    } else {
        img.into_rgb8().into_raw()
    };
    let mut chw = vec![0u8; hwc.len()];
    for c in 0..channels {
        for i in 0..h * w {
            chw[c * h * w + i] = hwc[i * channels + c];
        }
    }
    (h, w, chw)
}

/// Reads `dir/<class>/*` with the given class list (labels are indices into it), decoded
/// to `channels` (1 or 3) channels.
pub fn read_split(dir: &Path, classes: &[String], channels: usize) -> Result<ImageSet> {
    let files = list_split(dir, classes)?;
    let decoded: Vec<(usize, usize, Vec<u8>)> = files
        .par_iter()
        .map(|(p, _)| decode(p, channels))
        .collect::<Result<_>>()?;
    assemble(dir, &files, decoded, channels, classes)
}

/// The image files of `dir/<class>/*` with their labels, in class then byte order.
fn list_split(dir: &Path, classes: &[String]) -> Result<Vec<(PathBuf, u32)>> {
    let mut files = Vec::new();
    let present = class_names(dir)?;
    if let Some(extra) = present.iter().find(|c| !classes.contains(c)) {
        return Err(DataError::format(
            dir.join(extra),
            format!("class {extra:?} is not among the training classes {classes:?}"),
        ));
    }
    for (label, class) in classes.iter().enumerate() {
        let cdir = dir.join(class);
        if !cdir.is_dir() {
            continue;
        }
        let imgs: Vec<PathBuf> = sorted_entries(&cdir)?
            .into_iter()
            .filter(|p| p.is_file() && is_image(p))
            .collect();
        if imgs.is_empty() {
            return Err(DataError::format(
                &cdir,
                "empty class folder (no .png or .jpg files)",
            ));
        }
        files.extend(imgs.into_iter().map(|p| (p, label as u32)));
    }
    Ok(files)
}

/// One set from decoded CHW images, all of the first one's size.
fn assemble(
    dir: &Path,
    files: &[(PathBuf, u32)],
    decoded: Vec<(usize, usize, Vec<u8>)>,
    channels: usize,
    classes: &[String],
) -> Result<ImageSet> {
    let (h, w) = match decoded.first() {
        Some((h, w, _)) => (*h, *w),
        None => return Err(DataError::format(dir, "no images")),
    };
    let mut pixels = Vec::with_capacity(decoded.len() * channels * h * w);
    for ((ih, iw, px), (p, _)) in decoded.into_iter().zip(files) {
        if (ih, iw) != (h, w) {
            return Err(DataError::format(
                p,
                format!("image is {iw}x{ih}, the others are {w}x{h}"),
            ));
        }
        pixels.extend_from_slice(&px);
    }
    Ok(ImageSet {
        pixels,
        labels: files.iter().map(|(_, l)| *l).collect(),
        channels,
        height: h,
        width: w,
        classes: classes.to_vec(),
    })
}

/// Decoded RGB images of one split, with whether any of them has colour.
type RgbSplit = (Vec<(PathBuf, u32)>, Vec<(usize, usize, Vec<u8>)>, bool);

/// `dir`'s images decoded to RGB, with whether any of them has colour.
fn read_split_rgb(dir: &Path, classes: &[String]) -> Result<RgbSplit> {
    let files = list_split(dir, classes)?;
    let decoded: Vec<(usize, usize, Vec<u8>, bool)> = files
        .par_iter()
        .map(|(p, _)| {
            let img = image::open(p)
                .map_err(|e| DataError::format(p, format!("does not decode: {e}")))?;
            let color = img.color().has_color();
            let (h, w, chw) = to_chw(img, 3);
            Ok((h, w, chw, color))
        })
        .collect::<Result<_>>()?;
    let any_color = decoded.iter().any(|d| d.3);
    Ok((
        files,
        decoded.into_iter().map(|(h, w, v, _)| (h, w, v)).collect(),
        any_color,
    ))
}

/// Reads `root/train` and `root/test`; classes come from `root/train`, in sorted order.
/// The channel count is decided by every image of both splits: 3 if any has colour (grey
/// images then repeat their one channel, as torchvision's `convert("RGB")`), else 1.
pub fn load_split(root: &Path) -> Result<Split> {
    let (tr, te) = (root.join("train"), root.join("test"));
    for d in [&tr, &te] {
        if !d.is_dir() {
            return Err(DataError::io(
                d,
                std::io::Error::new(std::io::ErrorKind::NotFound, "no such folder"),
            ));
        }
    }
    let classes = class_names(&tr)?;
    let (train_files, train, train_color) = read_split_rgb(&tr, &classes)?;
    let (test_files, test, test_color) = read_split_rgb(&te, &classes)?;
    let channels = if train_color || test_color { 3 } else { 1 };
    // A grey image decoded to RGB holds its one channel three times: keep the first plane.
    let planes = |decoded: Vec<(usize, usize, Vec<u8>)>| -> Vec<(usize, usize, Vec<u8>)> {
        if channels == 3 {
            return decoded;
        }
        decoded
            .into_iter()
            .map(|(h, w, mut v)| {
                v.truncate(h * w);
                (h, w, v)
            })
            .collect()
    };
    Ok(Split {
        train: assemble(&tr, &train_files, planes(train), channels, &classes)?,
        test: assemble(&te, &test_files, planes(test), channels, &classes)?,
    })
}

/// `dir` itself if it holds `train/` and `test/`, else its only sub-folder that does.
pub fn find_split_root(dir: &Path) -> Result<PathBuf> {
    if dir.join("train").is_dir() && dir.join("test").is_dir() {
        return Ok(dir.to_path_buf());
    }
    let subs: Vec<PathBuf> = sorted_entries(dir)?
        .into_iter()
        .filter(|p| p.join("train").is_dir() && p.join("test").is_dir())
        .collect();
    match subs.as_slice() {
        [one] => Ok(one.clone()),
        [] => Err(DataError::format(
            dir,
            "no image folder here (expected train/ and test/ with one folder per class)",
        )),
        _ => Err(DataError::format(
            dir,
            format!("several image folders here: {subs:?}"),
        )),
    }
}
