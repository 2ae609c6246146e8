use super::*;

#[test]
fn shard_parses_zero_based_and_rejects_bad_input() {
    assert_eq!("0/2".parse::<Shard>(), Ok(Shard { index: 0, count: 2 }));
    assert_eq!("3/4".parse::<Shard>().unwrap().to_string(), "3/4");
    let e = "2/2".parse::<Shard>().unwrap_err();
    assert!(e.contains("out of range for 2 shards"), "{e}");
    assert!(e.contains("0-based"), "{e}");
    assert!("1/0".parse::<Shard>().unwrap_err().contains("at least 1"));
    assert!(
        "a/3"
            .parse::<Shard>()
            .unwrap_err()
            .contains("expected `i/n`")
    );
    assert!("3".parse::<Shard>().is_err());
    let s = Shard { index: 1, count: 3 };
    let owned: Vec<usize> = (0..8).filter(|&k| s.owns(k)).collect();
    assert_eq!(owned, vec![1, 4, 7]);
}
