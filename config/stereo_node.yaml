# stereo_node parameters, each at its default (casstereo_ros/params.py defines them,
# with ranges; `ros2 param describe /stereo_node <name>` shows them).
#   ros2 run casstereo_ros stereo_node --ros-args --params-file stereo_node.yaml
# "/**/stereo_node" matches the node in any namespace (a plain "stereo_node:" key only
# matches it in the root namespace).
/**/stereo_node:
  ros__parameters:
    # network
    preset: light_cas              # a bundled preset (another needs a weights file holding it)
    weights: ""                    # safetensors file; "": the preset's shipped weights
    device: auto                   # auto | cpu | cuda
    precision: fp32                # fp32 | bf16 | fp16 (CUDA only) | int8 (backend openvino)
    backend: torch                 # torch | onnxruntime | openvino (CPU; openvino also bf16, int8)
    max_disparity: 0.0             # search range in input pixels; 0: the network's whole range
    scale: 1.0                     # network input size / image size, 0 .. 2.0; outputs keep the image size; 0: max_disparity fills the range
    sgbm_fusion: false             # learned fusion with OpenCV SGBM (about 130-190 ms a 640x480 frame on 2 cores)
    propagation: false             # census propagation at depth edges (about 40-50 ms a 640x480 frame on 2 cores)
    plane_fit: false               # plane fitting in textureless segments (about 25-35 ms a 640x480 frame on 2 cores)
    confidence_threshold: 0.0      # lower confidence: NaN in disparity, depth and points2
    torch_threads: 0               # CPU threads of PyTorch (and of the ONNX backends, set when they load); 0: PyTorch's default
    # outputs (disparity and disparity/image are always published)
    publish_depth: true
    publish_confidence: true
    publish_color: true
    publish_points: false
    depth_encoding: 32FC1          # 32FC1 metres (NaN invalid) | 16UC1 millimetres (0 invalid)
    # inputs
    image_transport: raw           # raw | compressed (<image>/compressed, JPEG/PNG); read-only
    approximate_sync: false        # false: equal stamps (ExactTime)
    approximate_sync_tolerance_seconds: 0.0  # approximate: largest stamp difference; 0: no bound
    queue_size: 5                  # messages kept per input while waiting for a match
    max_image_pixels: 8294400      # larger images are rejected (3840 x 2160)
    # QoS of any topic, read at start-up, e.g. reliable image subscriptions:
    # qos_overrides:
    #   /left/image_rect:
    #     subscription:
    #       reliability: reliable
