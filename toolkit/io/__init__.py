"""Reading and writing points, label images and sensor files; every write is atomic."""
