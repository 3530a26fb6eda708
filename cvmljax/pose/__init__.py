"""From latents to poses: the rotation and centre heads (`heads`), the depth KNN (`knn`), the
codebook (`codebook`), the read-out maths shared by training, evaluation and serving
(`readout`) and the optional mesh refinement (`refine`)."""
