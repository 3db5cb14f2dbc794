//! Property tests: decoding arbitrary arrays with arbitrary metadata against
//! arbitrary port specs never panics, and whatever is accepted is consistent.

use arrow::array::{ArrayRef, BooleanArray, Float16Array, Float32Array, Int64Array, StringArray, UInt16Array, UInt8Array};
use half::f16;
use proptest::prelude::*;
use std::sync::Arc;
use unimpa_msg::node::decode_for;
use unimpa_msg::{Bindings, DType, Dim, MetadataParameters, NodeSchema, Parameter, Payload, PortSpec};

fn array() -> impl Strategy<Value = ArrayRef> {
    let f = prop_oneof![any::<f32>(), Just(f32::NAN), Just(f32::INFINITY), -2.0f32..2.0];
    prop_oneof![
        prop::collection::vec(f, 0..48).prop_map(|v| Arc::new(Float32Array::from(v)) as ArrayRef),
        prop::collection::vec(any::<u8>(), 0..200).prop_map(|v| Arc::new(UInt8Array::from(v)) as ArrayRef),
        prop::collection::vec(any::<i64>(), 0..16).prop_map(|v| Arc::new(Int64Array::from(v)) as ArrayRef),
        prop::collection::vec(any::<u16>(), 0..16).prop_map(|v| Arc::new(UInt16Array::from(v)) as ArrayRef),
        prop::collection::vec(any::<u16>(), 0..16)
            .prop_map(|v| Arc::new(Float16Array::from(v.into_iter().map(f16::from_bits).collect::<Vec<_>>())) as ArrayRef),
        prop::collection::vec(any::<bool>(), 0..16).prop_map(|v| Arc::new(BooleanArray::from(v)) as ArrayRef),
        prop::collection::vec(".{0,8}", 0..4).prop_map(|v| Arc::new(StringArray::from(v)) as ArrayRef),
        prop::collection::vec(prop::option::of(any::<f32>()), 0..8).prop_map(|v| Arc::new(Float32Array::from(v)) as ArrayRef),
    ]
}

fn param() -> impl Strategy<Value = Parameter> {
    prop_oneof![
        any::<bool>().prop_map(Parameter::Bool),
        prop_oneof![any::<i64>(), -3i64..70].prop_map(Parameter::Integer),
        prop_oneof![
            Just("float32".to_string()),
            Just("uint8".to_string()),
            Just("bfloat16".to_string()),
            Just("rgb8".to_string()),
            Just("png".to_string()),
            Just("[2, 3]".to_string()),
            ".{0,12}"
        ]
        .prop_map(Parameter::String),
        prop::collection::vec(prop_oneof![any::<i64>(), -2i64..9, Just(i64::MAX)], 0..5).prop_map(Parameter::ListInt),
        prop::collection::vec(any::<f64>(), 0..4).prop_map(Parameter::ListFloat),
        prop::collection::vec(prop_oneof![Just("float32".to_string()), Just("x".to_string())], 0..4)
            .prop_map(Parameter::ListString),
    ]
}

fn params() -> impl Strategy<Value = MetadataParameters> {
    let keys = prop_oneof![
        Just("dtype"),
        Just("shape"),
        Just("encoding"),
        Just("width"),
        Just("height"),
        Just("bundle_names"),
        Just("bundle_dtypes"),
        Just("bundle_ranks"),
        Just("bundle_dims"),
        Just("bundle_offsets"),
        Just("name"),
    ];
    prop::collection::vec((keys, param()), 0..8).prop_map(|kv| kv.into_iter().map(|(k, v)| (k.to_string(), v)).collect())
}

fn spec() -> impl Strategy<Value = PortSpec> {
    let dim = prop_oneof![(0usize..6).prop_map(Dim::Fixed), Just(Dim::Sym("K".into())), Just(Dim::Sym("F".into()))];
    (prop::sample::select(DType::ALL.to_vec()), prop::collection::vec(dim, 0..4), any::<bool>(), any::<bool>()).prop_map(
        |(dtype, shape, image, nonfinite)| {
            let mut s = PortSpec::tensor(dtype, &shape);
            if image {
                s.encoding = Some("rgb8".into());
            }
            s.allow_nonfinite = nonfinite;
            s
        },
    )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn decode_never_panics_and_accepted_messages_are_consistent(a in array(), p in params(), s in spec(), k in 1usize..5) {
        let b: Bindings = [("K".to_string(), k)].into();
        let len = a.len();
        match decode_for(&s, "x", a, &p, &b) {
            Err(e) => prop_assert!(e.to_string().starts_with("port 'x'"), "{e}"),
            Ok(Payload::Tensor(t)) => {
                prop_assert_eq!(t.dtype, s.dtype);
                prop_assert!(s.check("x", t.dtype, &t.shape, &b).is_ok());
                let bytes = t.dtype.size_of().unwrap();
                let elems = if t.array().data_type() == &arrow::datatypes::DataType::UInt8 && t.dtype != DType::Uint8 { len / bytes } else { len };
                prop_assert_eq!(t.numel(), elems);
                if t.dtype == DType::Float32 {
                    let v = t.values::<f32>().unwrap();
                    prop_assert_eq!(v.len(), t.numel());
                    prop_assert!(s.allow_nonfinite || v.iter().all(|x| x.is_finite()));
                }
            }
            Ok(Payload::Image(img)) => prop_assert_eq!(img.rgb().len(), img.width * img.height * 3),
            Ok(Payload::Text(_)) => prop_assert_eq!(s.dtype, DType::Utf8),
            Ok(Payload::Bundle(bd)) => {
                for e in &bd.entries {
                    prop_assert!(e.offset + e.nbytes() <= len);
                }
            }
        }
    }

    #[test]
    fn schema_yaml_never_panics(text in ".{0,200}") {
        let _ = NodeSchema::from_yaml(&text);
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(500))]

    /// Well-formed messages always decode, to exactly what was sent.
    #[test]
    fn valid_tensors_and_bundles_round_trip(rows in 1usize..6, cols in 1usize..6, seed in any::<u32>()) {
        use unimpa_msg::{BundleBuilder, TensorMsg, Bundle};
        let vals: Vec<f32> = (0..rows * cols).map(|i| ((seed as usize + i * 7919) % 1000) as f32 / 7.0).collect();
        let t = TensorMsg::from_vec(&[rows, cols], vals.clone()).unwrap();
        let s = PortSpec::tensor(DType::Float32, &[Dim::Sym("K".into()), Dim::Fixed(cols)]);
        let b: Bindings = [("K".to_string(), rows)].into();
        match decode_for(&s, "x", t.array().clone(), &t.params(), &b).unwrap() {
            Payload::Tensor(d) => prop_assert_eq!(&*d.values::<f32>().unwrap(), &vals[..]),
            other => prop_assert!(false, "decoded as {}", other.kind()),
        }
        let ints: Vec<i64> = (0..rows as i64).collect();
        let mut bb = BundleBuilder::new();
        bb.push("a", &[rows, cols], &vals).unwrap().push("b", &[rows], &ints).unwrap();
        let got = Bundle::decode("kv", bb.to_array(), &bb.params()).unwrap();
        prop_assert_eq!(&*got.get::<f32>("a").unwrap().1, &vals[..]);
        prop_assert_eq!(&*got.get::<i64>("b").unwrap().1, &ints[..]);
    }
}
