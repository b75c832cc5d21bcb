//! Layout reflection for the contract's `#[repr(C)]` structs and integer codes.
//!
//! Every header is declared once with the [`contract!`](crate::contract) macro, which emits the
//! struct (with `Pod`, `Zeroable`, `ZeroCopySend` and its explicit type name), compile-time size
//! and alignment assertions, and a [`Contract`] impl listing each field's name, offset, size,
//! type and doc comment. Codes are declared with [`code_enum!`](crate::code_enum) and bit sets
//! with [`bit_set!`](crate::bit_set). From these tables the crate renders, without a second
//! hand-written copy, the Python ctypes mirror and the byte-by-byte Markdown reference; a Python
//! test then checks that ctypes, which computes C layouts on its own, agrees with Rust.

/// One field of a contract struct, as laid out in memory.
#[derive(Debug, Clone)]
pub struct Field {
    pub name: &'static str,
    pub offset: usize,
    pub size: usize,
    /// Rust spelling of the type, e.g. `u32`, `[f32; 4]`, `Pose`.
    pub rust_type: String,
    /// ctypes spelling of the type, e.g. `ctypes.c_uint32`, `(ctypes.c_float * 4)`, `Pose`.
    pub ctype: String,
    pub doc: &'static str,
}

/// A struct of the shared-memory contract.
pub trait Contract: Sized {
    /// The iceoryx2 type name, identical in Rust and Python.
    const TYPE_NAME: &'static str;
    /// The struct's doc comment.
    fn doc() -> &'static str;
    fn fields() -> Vec<Field>;
    fn size() -> usize {
        core::mem::size_of::<Self>()
    }
    fn align() -> usize {
        core::mem::align_of::<Self>()
    }
}

/// How a field type is spelled in Rust docs and in ctypes.
pub trait CType {
    fn rust() -> String;
    fn ctype() -> String;
}

macro_rules! prim_ctype {
    ($($t:ty => $c:literal),* $(,)?) => {
        $(impl CType for $t {
            fn rust() -> String { stringify!($t).to_string() }
            fn ctype() -> String { $c.to_string() }
        })*
    };
}

prim_ctype!(
    u8 => "ctypes.c_uint8", u16 => "ctypes.c_uint16", u32 => "ctypes.c_uint32",
    u64 => "ctypes.c_uint64", i32 => "ctypes.c_int32", i64 => "ctypes.c_int64",
    f32 => "ctypes.c_float", f64 => "ctypes.c_double",
);

impl<T: CType, const N: usize> CType for [T; N] {
    fn rust() -> String {
        format!("[{}; {N}]", T::rust())
    }
    fn ctype() -> String {
        format!("({} * {N})", T::ctype())
    }
}

/// One variant of an integer code.
#[derive(Debug, Clone, Copy)]
pub struct Variant {
    pub name: &'static str,
    pub code: u32,
    pub doc: &'static str,
}

/// An enum carried as a checked `u32` code.
pub trait CodeEnum: Sized + Copy + TryFrom<u32, Error = crate::UnknownCode> + Into<u32> {
    const NAME: &'static str;
    fn doc() -> &'static str;
    fn variants() -> &'static [Variant];
}

/// A set of named bits carried in a `u32`.
pub trait BitSet {
    const NAME: &'static str;
    fn doc() -> &'static str;
    fn bits() -> &'static [Variant];
}

/// Declares a contract struct: see the module docs.
#[macro_export]
macro_rules! contract {
    (
        $(#[doc = $doc:literal])*
        #[type_name = $tn:tt, size = $size:literal, align = $align:literal]
        pub struct $name:ident {
            $( $(#[doc = $fdoc:literal])* pub $f:ident : $t:ty ),* $(,)?
        }
    ) => {
        $(#[doc = $doc])*
        #[repr(C)]
        #[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable, ZeroCopySend)]
        #[type_name($tn)]
        pub struct $name {
            $( $(#[doc = $fdoc])* pub $f: $t, )*
        }

        const _: () = assert!(core::mem::size_of::<$name>() == $size);
        const _: () = assert!(core::mem::align_of::<$name>() == $align);

        impl Default for $name {
            fn default() -> Self {
                bytemuck::Zeroable::zeroed()
            }
        }

        impl $crate::layout::Contract for $name {
            const TYPE_NAME: &'static str = $tn;
            fn doc() -> &'static str {
                concat!($($doc, "\n"),*)
            }
            fn fields() -> Vec<$crate::layout::Field> {
                vec![$(
                    $crate::layout::Field {
                        name: stringify!($f),
                        offset: core::mem::offset_of!($name, $f),
                        size: core::mem::size_of::<$t>(),
                        rust_type: <$t as $crate::layout::CType>::rust(),
                        ctype: <$t as $crate::layout::CType>::ctype(),
                        doc: concat!($($fdoc),*),
                    },
                )*]
            }
        }

        impl $crate::layout::CType for $name {
            fn rust() -> String { stringify!($name).to_string() }
            fn ctype() -> String { stringify!($name).to_string() }
        }
    };
}

/// Declares an enum carried as a checked `u32` code, with `TryFrom<u32>` and a stable name.
#[macro_export]
macro_rules! code_enum {
    (
        $(#[doc = $doc:literal])*
        pub enum $name:ident {
            $( $(#[doc = $vdoc:literal])* $v:ident = $n:literal => $s:literal ),* $(,)?
        }
    ) => {
        $(#[doc = $doc])*
        #[repr(u32)]
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        pub enum $name {
            $( $(#[doc = $vdoc])* $v = $n, )*
        }

        impl $name {
            /// The snake-case name used in logs, JSON and the Python mirror.
            pub const fn as_str(self) -> &'static str {
                match self { $( Self::$v => $s, )* }
            }
            /// Parses the snake-case name.
            pub fn from_name(name: &str) -> Option<Self> {
                match name { $( $s => Some(Self::$v), )* _ => None }
            }
        }

        impl TryFrom<u32> for $name {
            type Error = $crate::UnknownCode;
            fn try_from(code: u32) -> Result<Self, $crate::UnknownCode> {
                match code {
                    $( $n => Ok(Self::$v), )*
                    other => Err($crate::UnknownCode { kind: stringify!($name), code: other }),
                }
            }
        }

        impl From<$name> for u32 {
            fn from(v: $name) -> u32 {
                v as u32
            }
        }

        impl core::fmt::Display for $name {
            fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
                f.write_str(self.as_str())
            }
        }

        impl $crate::layout::CodeEnum for $name {
            const NAME: &'static str = stringify!($name);
            fn doc() -> &'static str {
                concat!($($doc, "\n"),*)
            }
            fn variants() -> &'static [$crate::layout::Variant] {
                &[$( $crate::layout::Variant { name: $s, code: $n, doc: concat!($($vdoc),*) }, )*]
            }
        }
    };
}

/// Declares a set of named bits as `u32` constants in a module-like unit struct.
#[macro_export]
macro_rules! bit_set {
    (
        $(#[doc = $doc:literal])*
        pub struct $name:ident {
            $( $(#[doc = $vdoc:literal])* const $v:ident = $n:literal => $s:literal; )*
        }
    ) => {
        $(#[doc = $doc])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq)]
        pub struct $name;

        impl $name {
            $( $(#[doc = $vdoc])* pub const $v: u32 = 1 << $n; )*
            /// Every bit this set defines.
            pub const ALL: u32 = 0 $( | (1 << $n) )*;

            /// Names of the bits set in `value`, in bit order.
            pub fn names(value: u32) -> impl Iterator<Item = &'static str> {
                <Self as $crate::layout::BitSet>::bits()
                    .iter()
                    .filter(move |b| value & (1 << b.code) != 0)
                    .map(|b| b.name)
            }
        }

        impl $crate::layout::BitSet for $name {
            const NAME: &'static str = stringify!($name);
            fn doc() -> &'static str {
                concat!($($doc, "\n"),*)
            }
            fn bits() -> &'static [$crate::layout::Variant] {
                &[$( $crate::layout::Variant { name: $s, code: $n, doc: concat!($($vdoc),*) }, )*]
            }
        }
    };
}
