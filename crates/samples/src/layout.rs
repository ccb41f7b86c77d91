//! The batch byte layout: one contiguous, versioned buffer for a batch of S scenes that a
//! trainer reads in place, without parsing.
//!
//! ```text
//! offset  field
//! 0       magic "SMBATCH\0"
//! 8       version u32, header bytes u32
//! 16      scenes u32, then views, history, others, lights, polylines, nodes, future,
//!         agent features, geometric features (u32 each)
//! 56      epoch u64, batch index u64
//! 72      array count u32, reserved u32
//! 80      array table: per array (kind u32, dtype u32, offset u64, bytes u64)
//! ...     arrays, each starting at a multiple of 64 bytes, in the table's order
//! ```
//!
//! Per-view arrays hold `S * views` rows, scene-major then view; per-scene arrays hold `S` rows.
//! All values are little-endian; masks are bytes 0 or 1.

use crate::LayoutError;

type Result<T> = std::result::Result<T, LayoutError>;

pub const MAGIC: [u8; 8] = *b"SMBATCH\0";
pub const VERSION: u32 = 1;
pub const ALIGN: usize = 64;
/// Continuous features of an agent step: local x, y, cos and sin of heading, vx, vy, signed
/// speed, yaw rate, acceleration, length, width, height.
pub const AGENT_FEATURES: usize = 12;
/// Geometric features of a map node or traffic light: |c|, c/|c|, v/|v|, |v|, |p + v - c|.
pub const GEO_FEATURES: usize = 7;
/// Bytes reserved for a scenario id (UTF-8, zero padded).
pub const SCENARIO_ID_BYTES: usize = 64;
const TABLE_START: usize = 80;
const TABLE_ENTRY: usize = 24;

/// Token counts of one agent-centric view.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    pub views: usize,
    pub history: usize,
    pub others: usize,
    pub lights: usize,
    pub polylines: usize,
    pub nodes: usize,
    pub future: usize,
}

impl Dims {
    /// The paper's dimensions with WOMD's 80 future steps.
    pub const WOMD: Dims =
        Dims { views: 8, history: 11, others: 48, lights: 24, polylines: 128, nodes: 20, future: 80 };
    /// The same with Argoverse 2's 60 future steps.
    pub const AV2: Dims = Dims { future: 60, ..Dims::WOMD };
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum DType {
    U8 = 1,
    F32 = 2,
    F64 = 3,
    I64 = 4,
    U64 = 5,
}

impl DType {
    pub fn size(self) -> usize {
        match self {
            DType::U8 => 1,
            DType::F32 => 4,
            DType::F64 | DType::I64 | DType::U64 => 8,
        }
    }
}

macro_rules! arrays {
    ($($kind:ident = $id:literal, $dtype:ident, $per_scene:literal, $count:expr, $doc:literal;)*) => {
        /// The arrays of a batch, in layout order.
        #[derive(Clone, Copy, Debug, PartialEq, Eq)]
        #[repr(u32)]
        pub enum Array {
            $(#[doc = $doc] $kind = $id,)*
        }

        impl Array {
            pub const ALL: &'static [Array] = &[$(Array::$kind,)*];

            pub fn dtype(self) -> DType {
                match self { $(Array::$kind => DType::$dtype,)* }
            }

            /// Whether the array has one row per scene (otherwise one per view).
            pub fn per_scene(self) -> bool {
                match self { $(Array::$kind => $per_scene,)* }
            }

            /// Elements in one row.
            pub fn row_len(self, dims: &Dims) -> usize {
                match self { $(Array::$kind => ($count)(dims),)* }
            }

            pub fn name(self) -> &'static str {
                match self { $(Array::$kind => stringify!($kind),)* }
            }

            fn from_id(id: u32) -> Option<Array> {
                match id { $($id => Some(Array::$kind),)* _ => None }
            }
        }
    };
}

arrays! {
    FocalCont = 1, F32, false, |d: &Dims| d.history * AGENT_FEATURES, "focal history [history, 12]";
    FocalMask = 2, U8, false, |d: &Dims| d.history, "focal step validity [history]";
    FocalType = 3, U8, false, |_d: &Dims| 1, "focal type: 0 vehicle, 1 pedestrian, 2 cyclist, 3 none";
    OtherCont = 4, F32, false, |d: &Dims| d.others * d.history * AGENT_FEATURES, "context agents [others, history, 12]";
    OtherMask = 5, U8, false, |d: &Dims| d.others * d.history, "context validity [others, history]";
    OtherType = 6, U8, false, |d: &Dims| d.others, "context agent types [others]";
    LightCont = 7, F32, false, |d: &Dims| d.history * d.lights * GEO_FEATURES, "traffic lights [history, lights, 7]";
    LightMask = 8, U8, false, |d: &Dims| d.history * d.lights, "traffic light validity [history, lights]";
    LightState = 9, U8, false, |d: &Dims| d.history * d.lights, "0 unknown, 1 stop, 2 caution, 3 go, 4 flashing";
    MapCont = 10, F32, false, |d: &Dims| d.polylines * d.nodes * GEO_FEATURES, "map nodes [polylines, nodes, 7]";
    MapMask = 11, U8, false, |d: &Dims| d.polylines * d.nodes, "map node validity [polylines, nodes]";
    MapClass = 12, U8, false, |d: &Dims| d.polylines, "polyline class, 0..11 in the order of MODEL.md";
    Target = 13, F32, false, |d: &Dims| d.future * 2, "future positions in the local frame [future, 2]";
    TargetMask = 14, U8, false, |d: &Dims| d.future, "future validity [future]";
    Roles = 15, U8, false, |_d: &Dims| 3, "is SDC, object of interest, track to predict";
    ViewValid = 16, U8, false, |_d: &Dims| 1, "slot holds an agent valid at the current step";
    RefPos = 17, F32, false, |_d: &Dims| 2, "view origin in the scene frame";
    RefRot = 18, F32, false, |_d: &Dims| 4, "view rotation in the scene frame: cos, -sin, sin, cos";
    WorldPose = 19, F64, false, |_d: &Dims| 3, "view origin and heading in the world frame: x, y, yaw";
    TrackId = 20, I64, false, |_d: &Dims| 1, "track id of the focal agent (-1 for padding)";
    ScenarioId = 21, U8, true, |_d: &Dims| SCENARIO_ID_BYTES, "scenario id, UTF-8, zero padded";
    ScenePosition = 22, U64, true, |_d: &Dims| 1, "position of the scene in its epoch's order";
    SceneStatus = 23, U8, true, |_d: &Dims| 1, "0 built, 1 skipped (unusable record: no valid view)";
}

/// Where each array of a batch of `scenes` scenes lies.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Layout {
    pub dims: Dims,
    pub scenes: usize,
    /// (offset, bytes) per array, indexed like `Array::ALL`.
    spans: Vec<(usize, usize)>,
    pub total_bytes: usize,
}

fn align(n: usize) -> usize {
    n.div_ceil(ALIGN) * ALIGN
}

impl Layout {
    pub fn new(dims: Dims, scenes: usize) -> Self {
        let header = align(TABLE_START + TABLE_ENTRY * Array::ALL.len());
        let mut offset = header;
        let mut spans = Vec::with_capacity(Array::ALL.len());
        for &array in Array::ALL {
            let rows = if array.per_scene() { scenes } else { scenes * dims.views };
            let bytes = rows * array.row_len(&dims) * array.dtype().size();
            spans.push((offset, bytes));
            offset = align(offset + bytes);
        }
        Layout { dims, scenes, spans, total_bytes: offset }
    }

    pub fn span(&self, array: Array) -> (usize, usize) {
        self.spans[array as usize - 1]
    }

    /// Bytes one scene adds to a batch (header excluded).
    pub fn bytes_per_scene(dims: Dims) -> usize {
        Array::ALL
            .iter()
            .map(|a| a.row_len(&dims) * a.dtype().size() * if a.per_scene() { 1 } else { dims.views })
            .sum()
    }

    fn write_header(&self, buf: &mut [u8], epoch: u64, batch_index: u64) {
        let d = &self.dims;
        buf[..8].copy_from_slice(&MAGIC);
        let header_bytes = self.spans[0].0 as u32;
        let u32s = [
            VERSION,
            header_bytes,
            self.scenes as u32,
            d.views as u32,
            d.history as u32,
            d.others as u32,
            d.lights as u32,
            d.polylines as u32,
            d.nodes as u32,
            d.future as u32,
            AGENT_FEATURES as u32,
            GEO_FEATURES as u32,
        ];
        for (i, v) in u32s.iter().enumerate() {
            buf[8 + 4 * i..12 + 4 * i].copy_from_slice(&v.to_le_bytes());
        }
        buf[56..64].copy_from_slice(&epoch.to_le_bytes());
        buf[64..72].copy_from_slice(&batch_index.to_le_bytes());
        buf[72..76].copy_from_slice(&(Array::ALL.len() as u32).to_le_bytes());
        buf[76..80].fill(0);
        for (i, (&array, &(offset, bytes))) in Array::ALL.iter().zip(&self.spans).enumerate() {
            let at = TABLE_START + TABLE_ENTRY * i;
            buf[at..at + 4].copy_from_slice(&(array as u32).to_le_bytes());
            buf[at + 4..at + 8].copy_from_slice(&(array.dtype() as u32).to_le_bytes());
            buf[at + 8..at + 16].copy_from_slice(&(offset as u64).to_le_bytes());
            buf[at + 16..at + 24].copy_from_slice(&(bytes as u64).to_le_bytes());
        }
        buf[TABLE_START + TABLE_ENTRY * Array::ALL.len()..header_bytes as usize].fill(0);
    }
}

fn read_u32(buf: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(buf[at..at + 4].try_into().expect("4 bytes"))
}

fn read_u64(buf: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(buf[at..at + 8].try_into().expect("8 bytes"))
}

/// A batch read in place from its bytes.
#[derive(Clone, Copy)]
pub struct BatchRef<'a> {
    bytes: &'a [u8],
    pub dims: Dims,
    pub scenes: usize,
    pub epoch: u64,
    pub batch_index: u64,
}

impl<'a> BatchRef<'a> {
    /// Checks magic, version, dimensions and the array table, then gives typed access.
    pub fn parse(bytes: &'a [u8]) -> Result<Self> {
        if bytes.len() < TABLE_START || bytes[..8] != MAGIC {
            return Err(LayoutError::BadMagic);
        }
        let version = read_u32(bytes, 8);
        if version != VERSION {
            return Err(LayoutError::Version { found: version, expected: VERSION });
        }
        let u = |i: usize| read_u32(bytes, 16 + 4 * i) as usize;
        let scenes = u(0);
        let dims =
            Dims { views: u(1), history: u(2), others: u(3), lights: u(4), polylines: u(5), nodes: u(6), future: u(7) };
        // The model divides its views by the scenes: a batch holds at least one of each.
        if scenes == 0 || dims.views == 0 {
            return Err(LayoutError::Table(format!("{scenes} scenes of {} views", dims.views)));
        }
        if u(8) != AGENT_FEATURES || u(9) != GEO_FEATURES {
            return Err(LayoutError::Table("feature counts differ from this build".into()));
        }
        let expected = Layout::new(dims, scenes);
        if bytes.len() < expected.total_bytes {
            return Err(LayoutError::Truncated { needed: expected.total_bytes, found: bytes.len() });
        }
        if read_u32(bytes, 72) as usize != Array::ALL.len() {
            return Err(LayoutError::Table("array count differs".into()));
        }
        for (i, &array) in Array::ALL.iter().enumerate() {
            let at = TABLE_START + TABLE_ENTRY * i;
            let entry = (Array::from_id(read_u32(bytes, at)), read_u32(bytes, at + 4));
            let span = (read_u64(bytes, at + 8) as usize, read_u64(bytes, at + 16) as usize);
            if entry != (Some(array), array.dtype() as u32) || span != expected.span(array) {
                return Err(LayoutError::Table(format!("entry {i} ({}) does not match", array.name())));
            }
        }
        Ok(BatchRef { bytes, dims, scenes, epoch: read_u64(bytes, 56), batch_index: read_u64(bytes, 64) })
    }

    pub fn as_bytes(&self) -> &'a [u8] {
        &self.bytes[..Layout::new(self.dims, self.scenes).total_bytes]
    }

    fn raw(&self, array: Array) -> &'a [u8] {
        let (offset, bytes) = Layout::new(self.dims, self.scenes).span(array);
        &self.bytes[offset..offset + bytes]
    }

    pub fn u8s(&self, array: Array) -> &'a [u8] {
        assert_eq!(array.dtype(), DType::U8, "{} is not u8", array.name());
        self.raw(array)
    }

    /// An f32 array in place; an error if the buffer is not 4-byte aligned.
    pub fn f32s(&self, array: Array) -> Result<&'a [f32]> {
        assert_eq!(array.dtype(), DType::F32, "{} is not f32", array.name());
        bytemuck::try_cast_slice(self.raw(array)).map_err(|_| LayoutError::Misaligned)
    }

    pub fn f64s(&self, array: Array) -> Result<&'a [f64]> {
        assert_eq!(array.dtype(), DType::F64, "{} is not f64", array.name());
        bytemuck::try_cast_slice(self.raw(array)).map_err(|_| LayoutError::Misaligned)
    }

    pub fn i64s(&self, array: Array) -> Result<&'a [i64]> {
        assert_eq!(array.dtype(), DType::I64, "{} is not i64", array.name());
        bytemuck::try_cast_slice(self.raw(array)).map_err(|_| LayoutError::Misaligned)
    }

    pub fn u64s(&self, array: Array) -> Result<&'a [u64]> {
        assert_eq!(array.dtype(), DType::U64, "{} is not u64", array.name());
        bytemuck::try_cast_slice(self.raw(array)).map_err(|_| LayoutError::Misaligned)
    }

    pub fn scenario_id(&self, scene: usize) -> &'a str {
        let raw = &self.u8s(Array::ScenarioId)[scene * SCENARIO_ID_BYTES..(scene + 1) * SCENARIO_ID_BYTES];
        let end = raw.iter().position(|&b| b == 0).unwrap_or(raw.len());
        std::str::from_utf8(&raw[..end]).unwrap_or("")
    }
}

/// Mutable slices of one view inside a batch buffer.
pub struct ViewMut<'a> {
    pub focal_cont: &'a mut [f32],
    pub focal_mask: &'a mut [u8],
    pub focal_type: &'a mut u8,
    pub other_cont: &'a mut [f32],
    pub other_mask: &'a mut [u8],
    pub other_type: &'a mut [u8],
    pub light_cont: &'a mut [f32],
    pub light_mask: &'a mut [u8],
    pub light_state: &'a mut [u8],
    pub map_cont: &'a mut [f32],
    pub map_mask: &'a mut [u8],
    pub map_class: &'a mut [u8],
    pub target: &'a mut [f32],
    pub target_mask: &'a mut [u8],
    pub roles: &'a mut [u8],
    pub view_valid: &'a mut u8,
    pub ref_pos: &'a mut [f32],
    pub ref_rot: &'a mut [f32],
    pub world_pose: &'a mut [f64],
    pub track_id: &'a mut i64,
}

impl ViewMut<'_> {
    /// Resets every value, as for a padded slot.
    pub fn clear(&mut self) {
        self.focal_cont.fill(0.0);
        self.focal_mask.fill(0);
        *self.focal_type = 3;
        self.other_cont.fill(0.0);
        self.other_mask.fill(0);
        self.other_type.fill(3);
        self.light_cont.fill(0.0);
        self.light_mask.fill(0);
        self.light_state.fill(0);
        self.map_cont.fill(0.0);
        self.map_mask.fill(0);
        self.map_class.fill(0);
        self.target.fill(0.0);
        self.target_mask.fill(0);
        self.roles.fill(0);
        *self.view_valid = 0;
        self.ref_pos.fill(0.0);
        // A padding view is a zero-filled agent, as in the reference: position 0, heading 0.
        self.ref_rot.copy_from_slice(&[1.0, 0.0, 0.0, 1.0]);
        self.world_pose.fill(0.0);
        *self.track_id = -1;
    }
}

/// Mutable slices of one scene: its views and its per-scene fields.
pub struct SceneMut<'a> {
    pub views: Vec<ViewMut<'a>>,
    pub scenario_id: &'a mut [u8],
    pub position: &'a mut u64,
    pub status: &'a mut u8,
}

impl ViewMut<'_> {
    /// The bytes of one per-view array in this view.
    fn bytes_mut(&mut self, array: Array) -> &mut [u8] {
        use bytemuck::{bytes_of_mut, cast_slice_mut};
        match array {
            Array::FocalCont => cast_slice_mut(self.focal_cont),
            Array::FocalMask => self.focal_mask,
            Array::FocalType => bytes_of_mut(self.focal_type),
            Array::OtherCont => cast_slice_mut(self.other_cont),
            Array::OtherMask => self.other_mask,
            Array::OtherType => self.other_type,
            Array::LightCont => cast_slice_mut(self.light_cont),
            Array::LightMask => self.light_mask,
            Array::LightState => self.light_state,
            Array::MapCont => cast_slice_mut(self.map_cont),
            Array::MapMask => self.map_mask,
            Array::MapClass => self.map_class,
            Array::Target => cast_slice_mut(self.target),
            Array::TargetMask => self.target_mask,
            Array::Roles => self.roles,
            Array::ViewValid => bytes_of_mut(self.view_valid),
            Array::RefPos => cast_slice_mut(self.ref_pos),
            Array::RefRot => cast_slice_mut(self.ref_rot),
            Array::WorldPose => cast_slice_mut(self.world_pose),
            Array::TrackId => bytes_of_mut(self.track_id),
            Array::ScenarioId | Array::ScenePosition | Array::SceneStatus => {
                unreachable!("{} is a per-scene array", array.name())
            }
        }
    }
}

impl SceneMut<'_> {
    /// Copies one array of this scene from `raw`, its bytes for all views in view order.
    pub fn copy_array(&mut self, array: Array, raw: &[u8]) {
        match array {
            Array::ScenarioId => self.scenario_id.copy_from_slice(&raw[..self.scenario_id.len()]),
            Array::ScenePosition => *self.position = u64::from_le_bytes(raw[..8].try_into().expect("8 bytes")),
            Array::SceneStatus => *self.status = raw[0],
            _ => {
                let mut at = 0;
                for view in self.views.iter_mut() {
                    let dst = view.bytes_mut(array);
                    dst.copy_from_slice(&raw[at..at + dst.len()]);
                    at += dst.len();
                }
            }
        }
    }

    pub fn set_scenario_id(&mut self, id: &str) {
        self.scenario_id.fill(0);
        let n = id.len().min(SCENARIO_ID_BYTES);
        self.scenario_id[..n].copy_from_slice(&id.as_bytes()[..n]);
    }
}

/// A batch being written in place into a buffer (shared memory or an aligned heap buffer).
pub struct BatchMut<'a> {
    layout: Layout,
    bytes: &'a mut [u8],
}

impl<'a> BatchMut<'a> {
    /// Writes the header into `bytes` (at least `layout.total_bytes` long, 8-byte aligned).
    pub fn new(bytes: &'a mut [u8], layout: Layout, epoch: u64, batch_index: u64) -> Result<Self> {
        if bytes.len() < layout.total_bytes {
            return Err(LayoutError::Truncated { needed: layout.total_bytes, found: bytes.len() });
        }
        if !(bytes.as_ptr() as usize).is_multiple_of(8) {
            return Err(LayoutError::Misaligned);
        }
        layout.write_header(bytes, epoch, batch_index);
        Ok(BatchMut { layout, bytes })
    }

    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// Splits the buffer into the slices of every scene.
    pub fn scenes(&mut self) -> Vec<SceneMut<'_>> {
        let layout = &self.layout;
        let dims = layout.dims;
        // Carve the arrays out in layout order, then hand each scene its rows.
        let mut rest: &mut [u8] = &mut self.bytes[..layout.total_bytes];
        let mut consumed = 0;
        let mut regions: Vec<&mut [u8]> = Vec::with_capacity(Array::ALL.len());
        for &array in Array::ALL {
            let (offset, bytes) = layout.span(array);
            let (_, tail) = std::mem::take(&mut rest).split_at_mut(offset - consumed);
            let (region, tail) = tail.split_at_mut(bytes);
            regions.push(region);
            rest = tail;
            consumed = offset + bytes;
        }
        let mut regions = regions.into_iter();
        let mut next = || regions.next().expect("one region per array");
        fn rows<T: bytemuck::Pod>(region: &mut [u8], len: usize) -> std::slice::ChunksExactMut<'_, T> {
            bytemuck::cast_slice_mut::<u8, T>(region).chunks_exact_mut(len.max(1))
        }
        let views = layout.scenes * dims.views;
        macro_rules! take {
            ($array:ident, $t:ty) => {
                rows::<$t>(next(), Array::$array.row_len(&dims))
            };
        }
        let mut focal_cont = take!(FocalCont, f32);
        let mut focal_mask = take!(FocalMask, u8);
        let mut focal_type = take!(FocalType, u8);
        let mut other_cont = take!(OtherCont, f32);
        let mut other_mask = take!(OtherMask, u8);
        let mut other_type = take!(OtherType, u8);
        let mut light_cont = take!(LightCont, f32);
        let mut light_mask = take!(LightMask, u8);
        let mut light_state = take!(LightState, u8);
        let mut map_cont = take!(MapCont, f32);
        let mut map_mask = take!(MapMask, u8);
        let mut map_class = take!(MapClass, u8);
        let mut target = take!(Target, f32);
        let mut target_mask = take!(TargetMask, u8);
        let mut roles = take!(Roles, u8);
        let mut view_valid = take!(ViewValid, u8);
        let mut ref_pos = take!(RefPos, f32);
        let mut ref_rot = take!(RefRot, f32);
        let mut world_pose = take!(WorldPose, f64);
        let mut track_id = take!(TrackId, i64);
        let mut scenario_id = take!(ScenarioId, u8);
        let mut position = take!(ScenePosition, u64);
        let mut status = take!(SceneStatus, u8);
        let mut all_views: Vec<ViewMut<'_>> = (0..views)
            .map(|_| ViewMut {
                focal_cont: focal_cont.next().expect("row"),
                focal_mask: focal_mask.next().expect("row"),
                focal_type: &mut focal_type.next().expect("row")[0],
                other_cont: other_cont.next().expect("row"),
                other_mask: other_mask.next().expect("row"),
                other_type: other_type.next().expect("row"),
                light_cont: light_cont.next().expect("row"),
                light_mask: light_mask.next().expect("row"),
                light_state: light_state.next().expect("row"),
                map_cont: map_cont.next().expect("row"),
                map_mask: map_mask.next().expect("row"),
                map_class: map_class.next().expect("row"),
                target: target.next().expect("row"),
                target_mask: target_mask.next().expect("row"),
                roles: roles.next().expect("row"),
                view_valid: &mut view_valid.next().expect("row")[0],
                ref_pos: ref_pos.next().expect("row"),
                ref_rot: ref_rot.next().expect("row"),
                world_pose: world_pose.next().expect("row"),
                track_id: &mut track_id.next().expect("row")[0],
            })
            .collect();
        let mut scenes = Vec::with_capacity(layout.scenes);
        for _ in 0..layout.scenes {
            let rest = all_views.split_off(dims.views);
            scenes.push(SceneMut {
                views: std::mem::replace(&mut all_views, rest),
                scenario_id: scenario_id.next().expect("row"),
                position: &mut position.next().expect("row")[0],
                status: &mut status.next().expect("row")[0],
            });
        }
        scenes
    }
}

/// A heap buffer with the 8-byte alignment the layout's f64 and i64 arrays need.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct AlignedBytes {
    words: Vec<u64>,
    len: usize,
}

impl AlignedBytes {
    pub fn zeroed(len: usize) -> Self {
        AlignedBytes { words: vec![0; len.div_ceil(8)], len }
    }

    pub fn as_slice(&self) -> &[u8] {
        &bytemuck::cast_slice(&self.words)[..self.len]
    }

    pub fn as_mut_slice(&mut self) -> &mut [u8] {
        &mut bytemuck::cast_slice_mut(&mut self.words)[..self.len]
    }
}
