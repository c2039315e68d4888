//! A ray-casting simulator of rooms, laser range finders and walking people.
