//! Images in dora-hub convention: a flat `UInt8` array with metadata
//! `encoding` (`rgb8`, `bgr8`, `jpeg`, `png`), `width`, `height`.
//!
//! Decoding always yields RGB8, HWC. `rgb8` input is kept as a view into the
//! message (no copy); `bgr8` is swizzled and compressed encodings are decoded
//! into a new buffer.

use crate::error::MsgError;
use crate::meta;
use arrow::array::{Array, ArrayRef, PrimitiveArray, UInt8Array};
use arrow::datatypes::UInt8Type;
use dora_node_api::{MetadataParameters, Parameter};
use std::sync::Arc;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    Rgb8,
    Bgr8,
    Jpeg,
    Png,
}

impl Encoding {
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s.to_ascii_lowercase().as_str() {
            "rgb8" => Encoding::Rgb8,
            "bgr8" => Encoding::Bgr8,
            "jpeg" | "jpg" | "mjpeg" => Encoding::Jpeg,
            "png" => Encoding::Png,
            _ => return None,
        })
    }
    pub fn name(self) -> &'static str {
        match self {
            Encoding::Rgb8 => "rgb8",
            Encoding::Bgr8 => "bgr8",
            Encoding::Jpeg => "jpeg",
            Encoding::Png => "png",
        }
    }
}

#[derive(Debug, Clone)]
enum Pixels {
    Shared(ArrayRef),
    Owned(Vec<u8>),
}

/// An RGB8 image, HWC, borrowed from the message when it arrived as `rgb8`.
#[derive(Debug, Clone)]
pub struct ImageMsg {
    pub width: usize,
    pub height: usize,
    /// The encoding the image arrived in.
    pub source_encoding: Encoding,
    pixels: Pixels,
}

impl ImageMsg {
    pub fn from_rgb8(width: usize, height: usize, data: Vec<u8>) -> Result<Self, MsgError> {
        if data.len() != width * height * 3 {
            return Err(MsgError::Image {
                port: "<outgoing>".into(),
                detail: format!("{}x{} rgb8 needs {} bytes, got {}", width, height, width * height * 3, data.len()),
            });
        }
        Ok(Self { width, height, source_encoding: Encoding::Rgb8, pixels: Pixels::Owned(data) })
    }

    /// RGB8 bytes, row-major HWC.
    pub fn rgb(&self) -> &[u8] {
        match &self.pixels {
            Pixels::Shared(a) => {
                a.as_any().downcast_ref::<PrimitiveArray<UInt8Type>>().map(|a| a.values().as_ref()).unwrap_or(&[])
            }
            Pixels::Owned(v) => v,
        }
    }

    pub fn is_zero_copy(&self) -> bool {
        matches!(self.pixels, Pixels::Shared(_))
    }

    /// Metadata + array to send this image as `rgb8`.
    pub fn encode(&self) -> (MetadataParameters, ArrayRef) {
        let mut p = MetadataParameters::new();
        p.insert("encoding".into(), Parameter::String("rgb8".into()));
        p.insert("width".into(), Parameter::Integer(self.width as i64));
        p.insert("height".into(), Parameter::Integer(self.height as i64));
        p.insert(meta::DTYPE.into(), Parameter::String("uint8".into()));
        p.insert(meta::SHAPE.into(), Parameter::ListInt(vec![self.height as i64, self.width as i64, 3]));
        let arr: ArrayRef = match &self.pixels {
            Pixels::Shared(a) => a.clone(),
            Pixels::Owned(v) => Arc::new(UInt8Array::from(v.clone())),
        };
        (p, arr)
    }

    /// Decodes an incoming image message.
    pub fn decode(port: &str, array: ArrayRef, params: &MetadataParameters) -> Result<Self, MsgError> {
        let err = |detail: String| MsgError::Image { port: port.into(), detail };
        let bytes = array
            .as_any()
            .downcast_ref::<PrimitiveArray<UInt8Type>>()
            .ok_or_else(|| err(format!("expected a UInt8 array, got {:?}", array.data_type())))?;
        if bytes.null_count() > 0 {
            return Err(err(format!("{} null bytes", bytes.null_count())));
        }
        if bytes.is_empty() {
            return Err(err("empty image".into()));
        }
        let enc_s = meta::get_str(params, port, "encoding")?.ok_or(MsgError::MissingMetadata {
            port: port.into(),
            key: "encoding",
            hint: "rgb8, bgr8, jpeg or png",
        })?;
        let encoding = Encoding::parse(enc_s)
            .ok_or_else(|| err(format!("unsupported encoding {enc_s:?} (expected rgb8, bgr8, jpeg or png)")))?;
        let dims = |key: &'static str| -> Result<Option<usize>, MsgError> {
            match meta::get_int(params, port, key)? {
                None => Ok(None),
                Some(v) if v > 0 && v <= 1 << 15 => Ok(Some(v as usize)),
                Some(v) => Err(MsgError::BadMetadata {
                    port: port.into(),
                    key,
                    detail: format!("{v} is not a usable image dimension (1..=32768)"),
                }),
            }
        };
        let (w, h) = (dims("width")?, dims("height")?);
        match encoding {
            Encoding::Rgb8 | Encoding::Bgr8 => {
                let (w, h) = match (w, h) {
                    (Some(w), Some(h)) => (w, h),
                    (None, _) => {
                        return Err(MsgError::MissingMetadata {
                            port: port.into(),
                            key: "width",
                            hint: "raw images need width and height",
                        })
                    }
                    (_, None) => {
                        return Err(MsgError::MissingMetadata {
                            port: port.into(),
                            key: "height",
                            hint: "raw images need width and height",
                        })
                    }
                };
                if bytes.len() != w * h * 3 {
                    return Err(err(format!("{} {}x{} needs {} bytes, got {}", encoding.name(), w, h, w * h * 3, bytes.len())));
                }
                let pixels = if encoding == Encoding::Rgb8 {
                    Pixels::Shared(array.clone())
                } else {
                    let mut v = bytes.values().to_vec();
                    for px in v.chunks_exact_mut(3) {
                        px.swap(0, 2);
                    }
                    Pixels::Owned(v)
                };
                Ok(Self { width: w, height: h, source_encoding: encoding, pixels })
            }
            Encoding::Png | Encoding::Jpeg => {
                let (width, height, rgb) = if encoding == Encoding::Png {
                    decode_png(bytes.values()).map_err(err)?
                } else {
                    decode_jpeg(bytes.values()).map_err(err)?
                };
                if let (Some(w), Some(h)) = (w, h) {
                    if (w, h) != (width, height) {
                        return Err(err(format!("metadata says {w}x{h}, the {} is {width}x{height}", encoding.name())));
                    }
                }
                Ok(Self { width, height, source_encoding: encoding, pixels: Pixels::Owned(rgb) })
            }
        }
    }
}

/// Decodes PNG bytes to RGB8 (gray, gray+alpha, RGBA and 16-bit are converted).
pub fn decode_png(data: &[u8]) -> Result<(usize, usize, Vec<u8>), String> {
    let mut dec = png::Decoder::new(std::io::Cursor::new(data));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec.read_info().map_err(|e| format!("bad PNG: {e}"))?;
    let size = reader.output_buffer_size();
    if size > 1 << 28 {
        return Err(format!("PNG too large ({size} bytes decoded)"));
    }
    let mut buf = vec![0u8; size];
    let info = reader.next_frame(&mut buf).map_err(|e| format!("bad PNG: {e}"))?;
    buf.truncate(info.buffer_size());
    let (w, h) = (info.width as usize, info.height as usize);
    let rgb = match info.color_type {
        png::ColorType::Rgb => buf,
        png::ColorType::Rgba => buf.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
        png::ColorType::Grayscale => buf.iter().flat_map(|&g| [g, g, g]).collect(),
        png::ColorType::GrayscaleAlpha => buf.chunks_exact(2).flat_map(|p| [p[0], p[0], p[0]]).collect(),
        png::ColorType::Indexed => return Err("indexed PNG was not expanded".into()),
    };
    if rgb.len() != w * h * 3 {
        return Err(format!("PNG {w}x{h} decoded to {} bytes", rgb.len()));
    }
    Ok((w, h, rgb))
}

/// Encodes RGB8 HWC pixels as PNG (fast compression: datasets are written once per frame).
pub fn encode_png(width: usize, height: usize, rgb: &[u8]) -> Result<Vec<u8>, String> {
    if rgb.len() != width * height * 3 {
        return Err(format!("{width}x{height} rgb8 needs {} bytes, got {}", width * height * 3, rgb.len()));
    }
    let mut out = Vec::with_capacity(rgb.len() / 2);
    {
        let mut enc = png::Encoder::new(&mut out, width as u32, height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Fast);
        let mut w = enc.write_header().map_err(|e| e.to_string())?;
        w.write_image_data(rgb).map_err(|e| e.to_string())?;
    }
    Ok(out)
}

fn decode_jpeg(data: &[u8]) -> Result<(usize, usize, Vec<u8>), String> {
    let mut dec = jpeg_decoder::Decoder::new(data);
    let px = dec.decode().map_err(|e| format!("bad JPEG: {e}"))?;
    let info = dec.info().ok_or("JPEG without header")?;
    let (w, h) = (info.width as usize, info.height as usize);
    let rgb = match info.pixel_format {
        jpeg_decoder::PixelFormat::RGB24 => px,
        jpeg_decoder::PixelFormat::L8 => px.iter().flat_map(|&g| [g, g, g]).collect(),
        other => return Err(format!("unsupported JPEG pixel format {other:?}")),
    };
    Ok((w, h, rgb))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(enc: &str, w: i64, h: i64) -> MetadataParameters {
        let mut p = MetadataParameters::new();
        p.insert("encoding".into(), Parameter::String(enc.into()));
        p.insert("width".into(), Parameter::Integer(w));
        p.insert("height".into(), Parameter::Integer(h));
        p
    }

    #[test]
    fn rgb_is_zero_copy_bgr_is_swizzled() {
        let data: Vec<u8> = (0..2 * 3 * 3).map(|i| i as u8).collect();
        let arr: ArrayRef = Arc::new(UInt8Array::from(data.clone()));
        let img = ImageMsg::decode("cam", arr.clone(), &params("rgb8", 3, 2)).unwrap();
        assert!(img.is_zero_copy());
        assert_eq!(img.rgb(), &data[..]);
        let img = ImageMsg::decode("cam", arr, &params("bgr8", 3, 2)).unwrap();
        assert_eq!(&img.rgb()[..3], &[2, 1, 0]);
    }

    #[test]
    fn png_round_trip_and_errors() {
        let rgb: Vec<u8> = (0..4 * 5 * 3).map(|i| (i * 7) as u8).collect();
        let png = encode_png(4, 5, &rgb).unwrap();
        let arr: ArrayRef = Arc::new(UInt8Array::from(png.clone()));
        let mut p = MetadataParameters::new();
        p.insert("encoding".into(), Parameter::String("png".into()));
        let img = ImageMsg::decode("cam", arr.clone(), &p).unwrap();
        assert_eq!((img.width, img.height), (4, 5));
        assert_eq!(img.rgb(), &rgb[..]);
        let e = ImageMsg::decode("cam", arr, &params("png", 5, 5)).unwrap_err();
        assert_eq!(e.to_string(), "port 'cam': image: metadata says 5x5, the png is 4x5");
        let trunc: ArrayRef = Arc::new(UInt8Array::from(png[..png.len() / 2].to_vec()));
        assert!(ImageMsg::decode("cam", trunc, &p).unwrap_err().to_string().contains("bad PNG"));
        let short: ArrayRef = Arc::new(UInt8Array::from(vec![0u8; 10]));
        assert_eq!(
            ImageMsg::decode("cam", short.clone(), &params("rgb8", 2, 2)).unwrap_err().to_string(),
            "port 'cam': image: rgb8 2x2 needs 12 bytes, got 10"
        );
        assert_eq!(
            ImageMsg::decode("cam", short, &params("yuv420", 2, 2)).unwrap_err().to_string(),
            "port 'cam': image: unsupported encoding \"yuv420\" (expected rgb8, bgr8, jpeg or png)"
        );
    }
}
