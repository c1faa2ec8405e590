// A build script, so that cargo builds the build-dependencies whose features this crate unifies.
fn main() {}
