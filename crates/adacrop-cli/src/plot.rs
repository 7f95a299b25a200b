//! PNG plots of training and adaptation curves (being written by the training helper).
