//! Image embeddings kept across llama.cpp policies. The sensitivity sweep opens one policy per
//! tensor group, most of them on the same mmproj bytes and all on the same frames, so every
//! frame's vision encode (on the 256M most of a frame: 1822 of 2278 ms in docs/runtime.md's
//! Q4_K_M bench) would be repeated with the same inputs and the same result. Entries are keyed
//! by the mmproj file's content, not its path, so a file rewritten in place (the search's
//! `mmproj-promoted.gguf`) is never served another file's embeddings, and two files with the
//! same bytes share them. Never used where encodes are timed.

use crate::artifact::FileDigest;
use crate::Result;
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

/// Embeddings by (mmproj content, frame pixels, image chunk). Clones share the store.
#[derive(Clone, Default)]
pub struct ImageEmbeddingCache(Arc<Mutex<Store>>);

/// (mmproj file's sha256, frame hash, image chunk of the frame).
type Key = (Arc<str>, [u8; 32], usize);

#[derive(Default)]
struct Store {
    embeddings: HashMap<Key, Arc<Vec<f32>>>,
}

impl ImageEmbeddingCache {
    pub fn new() -> Self {
        Self::default()
    }

    fn store(&self) -> std::sync::MutexGuard<'_, Store> {
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The mmproj's identity: the sha256 of its bytes, read when a policy opens.
    pub(crate) fn mmproj_hash(mmproj: &Path) -> Result<Arc<str>> {
        Ok(FileDigest::of(mmproj)?.sha256.into())
    }

    /// The frame's identity: its size and pixels.
    pub(crate) fn frame_hash(frame: &image::RgbImage) -> [u8; 32] {
        let mut h = Sha256::new();
        h.update(frame.width().to_le_bytes());
        h.update(frame.height().to_le_bytes());
        h.update(frame.as_raw());
        h.finalize().into()
    }

    pub(crate) fn get(&self, key: &Key) -> Option<Arc<Vec<f32>>> {
        self.store().embeddings.get(key).cloned()
    }

    pub(crate) fn put(&self, key: Key, embedding: Vec<f32>) {
        self.store().embeddings.insert(key, Arc::new(embedding));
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
    fn entries_are_kept_apart_by_mmproj_bytes_frame_and_chunk() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b, c) = (
            dir.path().join("a.gguf"),
            dir.path().join("b.gguf"),
            dir.path().join("c.gguf"),
        );
        std::fs::write(&a, b"a").unwrap();
        std::fs::write(&b, b"b").unwrap();
        std::fs::write(&c, b"a").unwrap();
        let ha = ImageEmbeddingCache::mmproj_hash(&a).unwrap();
        assert_eq!(
            ha,
            ImageEmbeddingCache::mmproj_hash(&c).unwrap(),
            "same bytes"
        );
        let hb = ImageEmbeddingCache::mmproj_hash(&b).unwrap();
        assert_ne!(ha, hb);
        let err = ImageEmbeddingCache::mmproj_hash(&dir.path().join("none.gguf"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("none.gguf"), "{err}");

        let cache = ImageEmbeddingCache::new();
        let f1 = ImageEmbeddingCache::frame_hash(&image::RgbImage::new(4, 4));
        let f2 = ImageEmbeddingCache::frame_hash(&image::RgbImage::new(4, 5));
        assert_ne!(f1, f2, "the size is part of a frame's identity");
        cache.put((ha.clone(), f1, 0), vec![1.0, 2.0]);
        assert_eq!(
            cache.get(&(ha.clone(), f1, 0)).unwrap().as_slice(),
            &[1.0, 2.0]
        );
        for other in [(ha.clone(), f1, 1), (ha.clone(), f2, 0), (hb, f1, 0)] {
            assert!(cache.get(&other).is_none(), "{other:?}");
        }
        assert!(
            cache.clone().get(&(ha, f1, 0)).is_some(),
            "clones share the store"
        );
    }
}
