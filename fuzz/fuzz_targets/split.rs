//! Splits one fuzzer input into the five files of a sparse model: five little-endian u16
//! lengths (the rigs/frames lengths 0xFFFF = absent), then the bytes, each file taking what is
//! left when its length runs past the end.

pub struct Split<'a> {
    pub files: [&'a [u8]; 5],
    pub present: [bool; 5],
}

pub fn split(data: &[u8]) -> Split<'_> {
    let (head, mut rest) = data.split_at(data.len().min(10));
    let mut files: [&[u8]; 5] = [&[]; 5];
    let mut present = [true; 5];
    for (i, file) in files.iter_mut().enumerate() {
        let len = match head.get(2 * i..2 * i + 2) {
            Some(b) => u16::from_le_bytes([b[0], b[1]]),
            None => 0,
        };
        if i >= 3 && len == u16::MAX {
            present[i] = false;
            continue;
        }
        let (f, r) = rest.split_at((len as usize).min(rest.len()));
        *file = f;
        rest = r;
    }
    Split { files, present }
}

pub fn model<'a>(s: &Split<'a>) -> porepatch::colmap::ModelBytes<'a> {
    porepatch::colmap::ModelBytes {
        cameras: s.files[0],
        images: s.files[1],
        points3d: s.files[2],
        rigs: s.present[3].then_some(s.files[3]),
        frames: s.present[4].then_some(s.files[4]),
    }
}
