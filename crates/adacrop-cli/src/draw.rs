//! Drawing keypoints and row lines on images (being written by the data/show helper).
