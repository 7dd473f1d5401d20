"""The torch-free inference runtime ("lite") for weights whose record lists ONNX graphs of their conv stacks.

numpy ports of the default model's no-grad forward and of the predictor's post-processing, the three conv stacks
(refinement U-Net, uncertainty U-Net, cue head) run by OpenCV's DNN module from ONNX graphs exported from the
shipped .pt (``python -m stereo_unc.lite.export``). ``stereo-unc predict --runtime auto`` uses it where it applies
(stereo_unc.lite.select), so a cold predict never imports torch.

Modules: ``census`` (grey, soft census, local cost), ``rows`` (row-neighbour features, devkit fill),
``resample`` (bilinear, padding, pooling), ``cues`` (cue maps), ``moments`` (MoG-EL moments), ``graphs`` (the ONNX
files, their sha256, cv2.dnn), ``model`` (the forward), ``predictor`` (LitePredictor), ``select`` (--runtime),
``export`` (writes the graphs and the record's [lite] table).
"""
