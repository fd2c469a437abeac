"""One decision from a frame and an instruction: preprocessing, the bundle, the constrained decoder
over the action tokens, the decode loop over the ONNX graphs, and the `Runtime` that ties them."""
