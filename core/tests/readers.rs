//! Readers name the file, the place and the problem.

use std::io::Write;

use objloc_core::io::{read_frame_csv, read_labels, read_pairs_csv, read_poses, read_scan, LabelFormat};

fn temp_file(name: &str, bytes: &[u8]) -> (tempfile::TempDir, std::path::PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(name);
    std::fs::File::create(&path).unwrap().write_all(bytes).unwrap();
    (dir, path)
}

#[test]
fn truncated_scan_is_refused_with_its_length() {
    let (_d, p) = temp_file("000001.bin", &[0u8; 16 * 3 + 5]);
    let e = read_scan(&p).unwrap_err().to_string();
    assert!(e.contains("000001.bin") && e.contains("53 bytes") && e.contains("multiple of 16"), "{e}");
}

#[test]
fn nan_in_scan_is_refused_with_its_offset() {
    let mut b = vec![0u8; 32];
    b[20..24].copy_from_slice(&f32::NAN.to_le_bytes());
    let (_d, p) = temp_file("x.bin", &b);
    let e = read_scan(&p).unwrap_err().to_string();
    assert!(e.contains("byte 16") && e.contains("point 1"), "{e}");
}

#[test]
fn label_count_must_match_the_scan() {
    let (_d, p) = temp_file("x.label", &[0u8; 40]);
    let e = read_labels(&p, 12, LabelFormat::Auto).unwrap_err().to_string();
    assert!(e.contains("10 labels for a scan of 12 points"), "{e}");
    let mut train = vec![0u8; 8];
    train[4] = 19;
    let (_d2, p2) = temp_file("y.label", &train);
    assert!(read_labels(&p2, 2, LabelFormat::Train).unwrap_err().to_string().contains("training id 19"));
}

#[test]
fn frame_csv_errors_name_the_line() {
    let (_d, p) =
        temp_file("000002.csv", b"x,y,z,class_idx,semantickitti_id,class_name\n1,2,3,10,80,pole\n1,nan,3,10,80,pole\n");
    let e = read_frame_csv(&p).unwrap_err().to_string();
    assert!(e.contains("line 3") && e.contains("not finite"), "{e}");
    let (_d, p) = temp_file("000003.csv", b"x,y,z,class_idx,semantickitti_id,class_name\n1,2,3,10,99,other\n");
    let e = read_frame_csv(&p).unwrap_err().to_string();
    assert!(e.contains("line 2") && e.contains("semantickitti_id 99"), "{e}");
    let (_d, p) = temp_file("000004.csv", b"x,y,z,class_idx,semantickitti_id,class_name\n1,2\n");
    assert!(read_frame_csv(&p).unwrap_err().to_string().contains("expected 6 fields"));
}

#[test]
fn pair_and_pose_errors_name_the_line() {
    let (_d, p) = temp_file(
        "pairs.csv",
        b"whatever header, not parsed\n10,3,1.0,1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1,extra\n11,4,1.0,1 0 0\n",
    );
    let e = read_pairs_csv(&p).unwrap_err().to_string();
    assert!(e.contains("line 3") && e.contains("3 numbers"), "{e}");
    let (_d, p) = temp_file("00.txt", b"1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0\n");
    assert!(read_poses(&p).unwrap_err().to_string().contains("line 2"));
    let (_d, p) = temp_file("pairs.csv", b"h\n10,3,1.0,1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1,extra,fields\n");
    let pairs = read_pairs_csv(&p).unwrap();
    assert_eq!((pairs[0].src_frame, pairs[0].que_frame), (10, 3));
}
