# Where the dataset archives come from (read by workflow/rules/data.smk and `python -m yopo download --sources`).
# <group>.archives.<archive>: url, sha256 (null = unknown: the download is then NOT verified, only its size is
# checked against the server's Content-Length and its zip/tar signature; an HTML page is refused), dest
# (folder under data/<group>/ the content goes to), strip (drop a single top-level folder of the archive).
# Archive names are the official ones (shared/reference/nocs_protocol.md §1). No SHA-256 of the official
# archives is published by their authors and none could be computed here (no internet access): every
# sha256 below is null. Fill them in after a first trusted download (`sha256sum data/raw/nocs/*.zip`, the
# 64 hex digits of the first column only) to make later downloads verified.
# Editing this file re-runs no Snakemake job (it is an ancient() input of data_download/data_extract, so
# the ~100 GB of archives are not deleted and fetched again). After filling in a sha256, verify an archive
# already downloaded with
#   python -m yopo download --sources workflow/sources.yaml --dataset nocs --archive X --out data/raw/nocs/X
# (a matching file is kept without any download; a mismatching one is downloaded again; for the HouseCat6D
# archives, which have no url, compare with `sha256sum` instead). After changing a
# url, delete data/raw/<group>/<archive> by hand; after changing a dest or strip, delete
# data/<group>/.extracted/<archive>.json; then run Snakemake again.
# The NOCS archives serve both real275 and camera25 (one shared root data/nocs/, as SPD's data/ folder).
nocs:
  home: https://github.com/hughw19/NOCS_CVPR2019
  archives:
    camera_train.zip:
      url: http://download.cs.stanford.edu/orion/nocs/camera_train.zip
      sha256: null
      dest: CAMERA/train
      strip: true
      note: "CAMERA train, ~275K images (train split of camera25)"
    camera_val25K.zip:
      url: http://download.cs.stanford.edu/orion/nocs/camera_val25K.zip
      sha256: null
      dest: CAMERA/val
      strip: true
      note: "CAMERA val = CAMERA25 test set"
    real_train.zip:
      url: http://download.cs.stanford.edu/orion/nocs/real_train.zip
      sha256: null
      dest: Real/train
      strip: true
      note: "REAL train, 7 scenes"
    real_test.zip:
      url: http://download.cs.stanford.edu/orion/nocs/real_test.zip
      sha256: null
      dest: Real/test
      strip: true
      note: "REAL test = REAL275, 6 scenes, 2754 frames"
    obj_models.zip:
      url: http://download.cs.stanford.edu/orion/nocs/obj_models.zip
      sha256: null
      dest: obj_models
      strip: true
      note: "meshes; CAMERA bbox.txt, REAL *_norm.txt metric sizes"
    gts.zip:
      url: http://download.cs.stanford.edu/orion/nocs/gts.zip
      sha256: null
      dest: gts
      strip: true
      note: "NOCS GT pickles (not needed: test GT comes from deformnet_eval nocs_results)"
    camera_composed_depth.zip:
      url: http://download.cs.stanford.edu/orion/nocs/camera_composed_depth.zip
      sha256: null
      dest: camera_full_depths
      strip: true
      note: "not needed by YOPO (RGB only; SPD aligns with _depth.png)"
    deformnet_eval.zip:
      # SPD (mentian/object-deformnet) README "Evaluation": results/nocs_results (test GT + gt_handle_visibility)
      url: https://drive.usercontent.google.com/download?id=1p72NdY4Bie_sra9U8zoUNI4fTrQZdbnc&export=download&confirm=t
      sha256: null
      dest: results
      strip: true
      note: "Google Drive may refuse scripted downloads; then fetch it in a browser from the SPD README link"
# HouseCat6D (CVPR'24, CC BY 4.0): links are handed out on https://sites.google.com/view/housecat6d.
# Neither stable URLs nor archive names could be verified here: every url is null. Download the scene
# archives by hand into data/raw/housecat6d/ under these names (one archive per scene folder of the
# toolbox layout, shared/reference/nocs_protocol.md §5), or extract them directly into data/housecat6d/
# and create the markers data/housecat6d/.extracted/<archive>.json yourself.
housecat6d:
  home: https://sites.google.com/view/housecat6d
  archives:
    scene01.zip: {url: null, sha256: null, dest: scene01, strip: true, note: "HouseCat6D scene scene01 (manual download)"}
    scene02.zip: {url: null, sha256: null, dest: scene02, strip: true, note: "HouseCat6D scene scene02 (manual download)"}
    scene03.zip: {url: null, sha256: null, dest: scene03, strip: true, note: "HouseCat6D scene scene03 (manual download)"}
    scene04.zip: {url: null, sha256: null, dest: scene04, strip: true, note: "HouseCat6D scene scene04 (manual download)"}
    scene05.zip: {url: null, sha256: null, dest: scene05, strip: true, note: "HouseCat6D scene scene05 (manual download)"}
    scene06.zip: {url: null, sha256: null, dest: scene06, strip: true, note: "HouseCat6D scene scene06 (manual download)"}
    scene07.zip: {url: null, sha256: null, dest: scene07, strip: true, note: "HouseCat6D scene scene07 (manual download)"}
    scene08.zip: {url: null, sha256: null, dest: scene08, strip: true, note: "HouseCat6D scene scene08 (manual download)"}
    scene09.zip: {url: null, sha256: null, dest: scene09, strip: true, note: "HouseCat6D scene scene09 (manual download)"}
    scene10.zip: {url: null, sha256: null, dest: scene10, strip: true, note: "HouseCat6D scene scene10 (manual download)"}
    scene11.zip: {url: null, sha256: null, dest: scene11, strip: true, note: "HouseCat6D scene scene11 (manual download)"}
    scene12.zip: {url: null, sha256: null, dest: scene12, strip: true, note: "HouseCat6D scene scene12 (manual download)"}
    scene13.zip: {url: null, sha256: null, dest: scene13, strip: true, note: "HouseCat6D scene scene13 (manual download)"}
    scene14.zip: {url: null, sha256: null, dest: scene14, strip: true, note: "HouseCat6D scene scene14 (manual download)"}
    scene15.zip: {url: null, sha256: null, dest: scene15, strip: true, note: "HouseCat6D scene scene15 (manual download)"}
    scene16.zip: {url: null, sha256: null, dest: scene16, strip: true, note: "HouseCat6D scene scene16 (manual download)"}
    scene17.zip: {url: null, sha256: null, dest: scene17, strip: true, note: "HouseCat6D scene scene17 (manual download)"}
    scene18.zip: {url: null, sha256: null, dest: scene18, strip: true, note: "HouseCat6D scene scene18 (manual download)"}
    scene19.zip: {url: null, sha256: null, dest: scene19, strip: true, note: "HouseCat6D scene scene19 (manual download)"}
    scene20.zip: {url: null, sha256: null, dest: scene20, strip: true, note: "HouseCat6D scene scene20 (manual download)"}
    scene21.zip: {url: null, sha256: null, dest: scene21, strip: true, note: "HouseCat6D scene scene21 (manual download)"}
    scene22.zip: {url: null, sha256: null, dest: scene22, strip: true, note: "HouseCat6D scene scene22 (manual download)"}
    scene23.zip: {url: null, sha256: null, dest: scene23, strip: true, note: "HouseCat6D scene scene23 (manual download)"}
    scene24.zip: {url: null, sha256: null, dest: scene24, strip: true, note: "HouseCat6D scene scene24 (manual download)"}
    scene25.zip: {url: null, sha256: null, dest: scene25, strip: true, note: "HouseCat6D scene scene25 (manual download)"}
    scene26.zip: {url: null, sha256: null, dest: scene26, strip: true, note: "HouseCat6D scene scene26 (manual download)"}
    scene27.zip: {url: null, sha256: null, dest: scene27, strip: true, note: "HouseCat6D scene scene27 (manual download)"}
    scene28.zip: {url: null, sha256: null, dest: scene28, strip: true, note: "HouseCat6D scene scene28 (manual download)"}
    scene29.zip: {url: null, sha256: null, dest: scene29, strip: true, note: "HouseCat6D scene scene29 (manual download)"}
    scene30.zip: {url: null, sha256: null, dest: scene30, strip: true, note: "HouseCat6D scene scene30 (manual download)"}
    scene31.zip: {url: null, sha256: null, dest: scene31, strip: true, note: "HouseCat6D scene scene31 (manual download)"}
    scene32.zip: {url: null, sha256: null, dest: scene32, strip: true, note: "HouseCat6D scene scene32 (manual download)"}
    scene33.zip: {url: null, sha256: null, dest: scene33, strip: true, note: "HouseCat6D scene scene33 (manual download)"}
    scene34.zip: {url: null, sha256: null, dest: scene34, strip: true, note: "HouseCat6D scene scene34 (manual download)"}
    test_scene1.zip: {url: null, sha256: null, dest: test_scene1, strip: true, note: "HouseCat6D scene test_scene1 (manual download)"}
    test_scene2.zip: {url: null, sha256: null, dest: test_scene2, strip: true, note: "HouseCat6D scene test_scene2 (manual download)"}
    test_scene3.zip: {url: null, sha256: null, dest: test_scene3, strip: true, note: "HouseCat6D scene test_scene3 (manual download)"}
    test_scene4.zip: {url: null, sha256: null, dest: test_scene4, strip: true, note: "HouseCat6D scene test_scene4 (manual download)"}
    test_scene5.zip: {url: null, sha256: null, dest: test_scene5, strip: true, note: "HouseCat6D scene test_scene5 (manual download)"}
    obj_models_small_size_final.zip: {url: null, sha256: null, dest: obj_models_small_size_final, strip: true, note: "HouseCat6D meshes (not needed by the converter)"}
