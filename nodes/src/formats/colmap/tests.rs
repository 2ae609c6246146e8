use super::fixture::*;
use super::*;

fn sample() -> ColmapModel {
    let mut cams = vec![pinhole(3, 8, 6, 10.0)];
    cams.push(ColmapCamera {
        id: 9,
        model: CameraModel::from_name("OPENCV").unwrap(),
        width: 8,
        height: 6,
        params: vec![10.0, 11.0, 4.0, 3.0, 0.1, -0.01, 0.0, 0.0],
    });
    let images = vec![
        image(5, 3, "b.jpg", [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
        image(2, 9, "sub dir/a.jpg", [0.9, 0.1, 0.0, 0.0], [1.0, 0.0, 0.0]),
        image(40, 3, "empty.jpg", [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
    ];
    let mut m = model(
        cams,
        images,
        &[(7, [0.0, 0.0, 5.0], &[5, 2]), (100, [0.5, 0.2, 6.0], &[2])],
    );
    m.images.get_mut(&5).unwrap().points2d.push(Point2D {
        xy: [1.0, 2.0],
        point3d_id: None,
    });
    m
}

#[test]
fn text_and_binary_round_trip() {
    let m = sample();
    let dir = tempfile::tempdir().unwrap();
    write_text(&dir.path().join("t"), &m);
    write_binary(&dir.path().join("b"), &m);
    assert_eq!(ColmapModel::read(&dir.path().join("t")).unwrap(), m);
    assert_eq!(ColmapModel::read(&dir.path().join("b")).unwrap(), m);
}

#[test]
fn binary_is_preferred_and_model_folder_is_found() {
    let m = sample();
    let mut other = m.clone();
    other.images.remove(&40);
    let dir = tempfile::tempdir().unwrap();
    let sparse = dir.path().join("sparse/0");
    write_text(&sparse, &other);
    write_binary(&sparse, &m);
    assert_eq!(ColmapModel::find(dir.path()).unwrap(), sparse);
    assert_eq!(ColmapModel::read(&sparse).unwrap(), m, "the .bin files win");
    // A half binary model is not binary.
    fs::remove_file(sparse.join("points3D.bin")).unwrap();
    assert_eq!(ColmapModel::read(&sparse).unwrap(), other);
    let empty = tempfile::tempdir().unwrap();
    let e = ColmapModel::find(empty.path()).unwrap_err().to_string();
    assert!(e.contains("no COLMAP model found"), "{e}");
}

#[test]
fn pose_from_quaternion() {
    let img = image(1, 1, "x", [2.0, 0.0, 0.0, 0.0], [1.0, 2.0, 3.0]);
    let m = img.cam_from_world().unwrap();
    assert_eq!(
        m,
        Matrix4::new(
            1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 2.0, 0.0, 0.0, 1.0, 3.0, 0.0, 0.0, 0.0, 1.0
        )
    );
    // 90 degrees about z: x axis goes to y.
    let h = std::f64::consts::FRAC_1_SQRT_2;
    let m = image(1, 1, "x", [h, 0.0, 0.0, h], [0.0; 3])
        .cam_from_world()
        .unwrap();
    let v = m * nalgebra::Vector4::new(1.0, 0.0, 0.0, 1.0);
    assert!((v - nalgebra::Vector4::new(0.0, 1.0, 0.0, 1.0)).norm() < 1e-12);
    assert!(
        image(1, 1, "x", [0.0; 4], [0.0; 3])
            .cam_from_world()
            .is_none()
    );
}

#[test]
fn truncated_binary_files() {
    let dir = tempfile::tempdir().unwrap();
    write_binary(dir.path(), &sample());
    let cams = dir.path().join("cameras.bin");
    let full = fs::read(&cams).unwrap();
    // 8 count bytes + a 56-byte PINHOLE record: byte 70 is inside camera 2.
    fs::write(&cams, &full[..70]).unwrap();
    let e = ColmapModel::read(dir.path()).unwrap_err().to_string();
    assert!(
        e.ends_with("cameras.bin: truncated at byte 70 (camera 2 of 2)"),
        "{e}"
    );
    fs::write(&cams, &full[..5]).unwrap();
    let e = ColmapModel::read(dir.path()).unwrap_err().to_string();
    assert!(
        e.ends_with("cameras.bin: truncated at byte 5 (no camera count)"),
        "{e}"
    );
    // A huge count must fail on the data, not allocate.
    let mut huge = u64::MAX.to_le_bytes().to_vec();
    huge.extend(&full[8..]);
    fs::write(&cams, &huge).unwrap();
    let e = ColmapModel::read(dir.path()).unwrap_err().to_string();
    assert!(
        e.contains("truncated at byte") && e.contains(&format!("camera 3 of {}", u64::MAX)),
        "{e}"
    );
    fs::write(&cams, &full).unwrap();

    let images = dir.path().join("images.bin");
    let mut b = fs::read(&images).unwrap();
    // Point-count field of the first image set to 2^60.
    let name_end = 8 + 4 + 56 + 4 + b[8 + 4 + 56 + 4..].iter().position(|&c| c == 0).unwrap() + 1;
    b[name_end..name_end + 8].copy_from_slice(&(1u64 << 60).to_le_bytes());
    fs::write(&images, &b).unwrap();
    let e = ColmapModel::read(dir.path()).unwrap_err().to_string();
    assert!(
        e.contains("images.bin: truncated at byte") && e.contains("(image 1 of 3)"),
        "{e}"
    );
}

#[test]
fn unknown_binary_camera_model() {
    let dir = tempfile::tempdir().unwrap();
    write_binary(dir.path(), &sample());
    let cams = dir.path().join("cameras.bin");
    let mut b = fs::read(&cams).unwrap();
    b[12..16].copy_from_slice(&99i32.to_le_bytes());
    fs::write(&cams, &b).unwrap();
    let e = ColmapModel::read(dir.path()).unwrap_err().to_string();
    assert!(
        e.ends_with("cameras.bin: camera 1 of 2: camera 3 has unknown model id 99"),
        "{e}"
    );
}

#[test]
fn text_errors_name_the_line() {
    let dir = tempfile::tempdir().unwrap();
    let m = sample();
    let read = |file: &str, text: &str| {
        write_text(dir.path(), &m);
        fs::write(dir.path().join(file), text).unwrap();
        ColmapModel::read(dir.path()).unwrap_err().to_string()
    };
    let e = read("cameras.txt", "# c\n3 PINHOLE 8 6 10 10 4\n");
    assert!(
        e.ends_with("cameras.txt:2: PINHOLE takes 4 parameters, found 3"),
        "{e}"
    );
    let e = read(
        "cameras.txt",
        "3 PINHOLE 8 6 10 10 4 3\n3 PINHOLE 8 6 10 10 4 3\n",
    );
    assert!(e.ends_with("cameras.txt:2: duplicate camera id 3"), "{e}");
    let e = read("cameras.txt", "3 FISHEYE42 8 6 1\n");
    assert!(
        e.ends_with("cameras.txt:1: unknown camera model `FISHEYE42`"),
        "{e}"
    );
    let e = read("images.txt", "# i\n\n5 1 0 0 0 0 0 0 3 b.jpg\n1 2 -1 4 5\n");
    assert!(
        e.ends_with("images.txt:4: expected `X Y POINT3D_ID` triples, found 5 numbers"),
        "{e}"
    );
    let e = read("images.txt", "5 1 0 0 0 0 0 3 b.jpg\n\n");
    assert!(
        e.ends_with(
            "images.txt:1: expected `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`, found 9 fields"
        ),
        "{e}"
    );
    let e = read("images.txt", "5 1 0 0 0 0 0 0 4 b.jpg\n\n");
    assert!(
        e.ends_with("images.txt: image 5 `b.jpg` uses camera 4, which cameras.txt lacks"),
        "{e}"
    );
    let e = read("points3D.txt", "7 0 0 5 1 2 3 0.5 5\n");
    assert!(
        e.contains("points3D.txt:1: expected `POINT3D_ID X Y Z R G B ERROR`"),
        "{e}"
    );
    let e = read("points3D.txt", "7 0 0 5 1 2 300 0.5 5 0\n");
    assert!(
        e.ends_with("points3D.txt:1: expected a colour byte, found `300`"),
        "{e}"
    );
}

#[test]
fn image_without_features_keeps_its_empty_points_line() {
    let dir = tempfile::tempdir().unwrap();
    write_text(dir.path(), &sample());
    let m = ColmapModel::read(dir.path()).unwrap();
    assert!(m.images[&40].points2d.is_empty());
    assert_eq!(m.images[&2].name, "sub dir/a.jpg");
    assert_eq!(m.images[&2].observed_points().collect::<Vec<_>>(), [7, 100]);
}
