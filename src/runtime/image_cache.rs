//! Image embeddings kept across llama.cpp policies that share one mmproj file. The sensitivity
//! sweep opens one policy per text tensor, each on the same F32 mmproj and the same frames, so
//! every frame's vision encode (on the 256M most of a frame: 1822 of 2278 ms in docs/runtime.md's
//! Q4_K_M bench) would be repeated with the same inputs and the same result. Never used where
//! encodes are timed.

use crate::{Error, Result};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// Embeddings by (frame pixels, image chunk), for the one mmproj file it is bound to. Clones
/// share the store.
#[derive(Clone, Default)]
pub struct ImageEmbeddingCache(Arc<Mutex<Store>>);

#[derive(Default)]
struct Store {
    mmproj: Option<PathBuf>,
    /// By (frame hash, image chunk of the frame).
    embeddings: HashMap<([u8; 32], usize), Arc<Vec<f32>>>,
}

impl ImageEmbeddingCache {
    pub fn new() -> Self {
        Self::default()
    }

    fn store(&self) -> std::sync::MutexGuard<'_, Store> {
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Ties the cache to `mmproj` on first use; another file is refused, since its embeddings
    /// differ.
    pub(crate) fn bind(&self, mmproj: &Path) -> Result<()> {
        let path = mmproj
            .canonicalize()
            .unwrap_or_else(|_| mmproj.to_path_buf());
        let mut s = self.store();
        match &s.mmproj {
            None => s.mmproj = Some(path),
            Some(bound) if *bound == path => {}
            Some(bound) => {
                return Err(Error::Invalid(format!(
                    "an image-embedding cache made for {} cannot serve {}",
                    bound.display(),
                    mmproj.display()
                )))
            }
        }
        Ok(())
    }

    /// The frame's identity: its size and pixels.
    pub(crate) fn frame_hash(frame: &image::RgbImage) -> [u8; 32] {
        let mut h = Sha256::new();
        h.update(frame.width().to_le_bytes());
        h.update(frame.height().to_le_bytes());
        h.update(frame.as_raw());
        h.finalize().into()
    }

    pub(crate) fn get(&self, frame: &[u8; 32], chunk: usize) -> Option<Arc<Vec<f32>>> {
        self.store().embeddings.get(&(*frame, chunk)).cloned()
    }

    pub(crate) fn put(&self, frame: [u8; 32], chunk: usize, embedding: Vec<f32>) {
        self.store()
            .embeddings
            .insert((frame, chunk), Arc::new(embedding));
    }
}

impl PartialEq for ImageEmbeddingCache {
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.0, &other.0)
    }
}

impl std::fmt::Debug for ImageEmbeddingCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n = self.store().embeddings.len();
        write!(f, "ImageEmbeddingCache({n} embeddings)")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cache_serves_one_mmproj_only_and_holds_each_frame_and_chunk_apart() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a.gguf"), dir.path().join("b.gguf"));
        std::fs::write(&a, b"a").unwrap();
        std::fs::write(&b, b"b").unwrap();
        let cache = ImageEmbeddingCache::new();
        cache.bind(&a).unwrap();
        cache.bind(&dir.path().join(".").join("a.gguf")).unwrap();
        let err = cache.bind(&b).unwrap_err().to_string();
        assert!(err.contains("b.gguf"), "{err}");

        let f1 = ImageEmbeddingCache::frame_hash(&image::RgbImage::new(4, 4));
        let f2 = ImageEmbeddingCache::frame_hash(&image::RgbImage::new(4, 5));
        assert_ne!(f1, f2, "the size is part of a frame's identity");
        cache.put(f1, 0, vec![1.0, 2.0]);
        assert_eq!(cache.get(&f1, 0).unwrap().as_slice(), &[1.0, 2.0]);
        assert!(cache.get(&f1, 1).is_none() && cache.get(&f2, 0).is_none());
        assert!(
            cache.clone().get(&f1, 0).is_some(),
            "clones share the store"
        );
    }
}
