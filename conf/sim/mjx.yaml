backend: mjx
recognition_accuracy: 0.9
