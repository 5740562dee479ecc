"""3D hand keypoints: source formats, the hand frame, FK of a hand model to keypoints, the model fit."""
