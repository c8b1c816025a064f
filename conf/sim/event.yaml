backend: event
recognition_accuracy: 0.9
