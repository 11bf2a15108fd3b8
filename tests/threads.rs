//! The process thread settings (its own test binary: it changes the environment).

#[test]
fn thread_settings_fill_in_what_the_user_left_unset() {
    std::env::set_var("CANDLE_NUM_THREADS", "3");
    std::env::remove_var("CANDLE_BARRIER_POOL_SPIN_LIMIT");
    std::env::remove_var("RAYON_NUM_THREADS");
    contractive_deq::configure_threads();
    // The user's value wins; the others get the measured defaults.
    assert_eq!(std::env::var("CANDLE_NUM_THREADS").unwrap(), "3");
    assert_eq!(
        std::env::var("CANDLE_BARRIER_POOL_SPIN_LIMIT").unwrap(),
        "0"
    );
    let n = std::thread::available_parallelism().map_or(1, |n| n.get());
    assert_eq!(std::env::var("RAYON_NUM_THREADS").unwrap(), n.to_string());
}
