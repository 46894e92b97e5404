"""benchmarks.bench_verification scene specs: ``QUERY_FRAMES`` ``rest`` queries the frames the map leaves out."""
from __future__ import annotations

from benchmarks.bench_verification import query_images
from semcond_core.datasets import load_dataset


def test_rest_queries_every_frame_the_map_leaves_out_in_dataset_order(shared_data):
    scene = f"colmap:{shared_data / 'scenes' / 'bundler-kermit'}"
    every = [im.name for im in load_dataset(scene, "all").images]
    mapped = [im.name for im in load_dataset(scene, "every=3").images]
    rest = [im.name for im in query_images(scene, "every=3", scene, "rest")]
    assert mapped == every[0::3] and len(every) == 9
    assert rest == [n for n in every if n not in mapped] and len(rest) == 6
    # the queries keep their ground truth: the same posed images the loader gives
    truth = {im.name: im.cam_from_world.matrix for im in load_dataset(scene, "all").images}
    assert all((im.cam_from_world.matrix == truth[im.name]).all() for im in query_images(scene, "every=3", scene, "rest"))


def test_other_query_frames_are_the_dataset_selection(shared_data):
    scene = f"colmap:{shared_data / 'scenes' / 'bundler-kermit'}"
    assert [im.name for im in query_images(scene, "even", scene, "odd")] == \
        [im.name for im in load_dataset(scene, "odd").images]
