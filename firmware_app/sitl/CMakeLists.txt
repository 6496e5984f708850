# nanonav in the native (SITL) Crazyflie firmware: the CrazySim fork's `cf2`
# executable with the app linked in, for firmware-in-the-loop runs.
#
#   cmake -S firmware_app/sitl -B <build> -DCF2_SITL_ROOT=<crazyflie-firmware-sitl>
#   make -C <build> cf2            # <build>/cf2_sitl/cf2
#
# CF2_SITL_ROOT is an unpacked, patched (sitl-no-gazebo.patch and the
# version-no-git patch) tree of the fork; ocu/sim/fil/build.py does all of it.
# Nothing in that tree is edited: its sitl_make/CMakeLists.txt is added as a
# subdirectory and its `cf2` target is extended from here. That works because
# the fork's list locates everything from CMAKE_CURRENT_SOURCE_DIR (its only
# use of CMAKE_SOURCE_DIR, CF2_SITL_BINARY_DIR, is never read) and sets its
# flags with directory-scoped variables (CMAKE_C_FLAGS, include_directories),
# which stay inside its own directory.
#
# What is added:
#   - src/modules/src/app_handler.c in `cf2`, and CONFIG_APP_ENABLE=1,
#     CONFIG_APP_PRIORITY=1, CONFIG_APP_STACKSIZE=350 on the whole target, as
#     the firmware's Kconfig does (system.c calls appInit() under
#     CONFIG_APP_ENABLE), with the values of firmware_app/app-config;
#   - the app's four sources as their own object library, `nanonav_app`, whose
#     include directory (firmware_app/) is PRIVATE: the app's planner.h and the
#     high-level commander's src/modules/interface/planner.h share a name, and
#     neither may see the other. The library is compiled with the firmware's
#     include directories, definitions and non-warning flags, and with the
#     app's own warnings as errors (those of firmware_app/Makefile's `arm`
#     goal); the firmware's sources keep their own flags;
#   - a check before each link of `cf2` (check_includes.cmake) that reads the
#     compiler's dependency files: the high-level commander's sources, compiled
#     as cf2 compiles them, included the firmware's planner.h, the app's
#     sources firmware_app/planner.h.
cmake_minimum_required(VERSION 3.18)
project(nanonav_sitl C)

set(CF2_SITL_ROOT "" CACHE PATH
  "An unpacked, patched crazyflie-firmware-sitl tree (the CrazySim fork)")
set(NANONAV_SETPOINT_PRIORITY "" CACHE STRING
  "Commander priority of the app's setpoints (empty: the app's default)")

if(NOT CF2_SITL_ROOT OR NOT EXISTS "${CF2_SITL_ROOT}/sitl_make/CMakeLists.txt")
  message(FATAL_ERROR
    "CF2_SITL_ROOT='${CF2_SITL_ROOT}' has no sitl_make/CMakeLists.txt: pass "
    "-DCF2_SITL_ROOT=<unpacked, patched crazyflie-firmware-sitl>")
endif()
get_filename_component(CF2_SITL_ROOT "${CF2_SITL_ROOT}" ABSOLUTE)

# The fork's list sets CMAKE_BUILD_TYPE to Release in its own scope; the app
# is built the same way.
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

# The checks below read the compiler's own dependency output (-MD).
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)

add_subdirectory("${CF2_SITL_ROOT}/sitl_make" cf2_sitl)

get_filename_component(NANONAV_APP_DIR "${CMAKE_CURRENT_SOURCE_DIR}/.." ABSOLUTE)
set(NANONAV_APP_SOURCES
  "${NANONAV_APP_DIR}/app_main.c"
  "${NANONAV_APP_DIR}/planner.c"
  "${NANONAV_APP_DIR}/sm.c"
  "${NANONAV_APP_DIR}/nav_protocol.c")

# --- the firmware side: the app handler and the app's Kconfig values ---------
target_sources(cf2 PRIVATE "${CF2_SITL_ROOT}/src/modules/src/app_handler.c")
target_compile_definitions(cf2 PRIVATE
  CONFIG_APP_ENABLE=1 CONFIG_APP_PRIORITY=1 CONFIG_APP_STACKSIZE=350)

# --- the app: its own library --------------------------------------------------
add_library(nanonav_app OBJECT ${NANONAV_APP_SOURCES})
# Only the app's own sources see firmware_app/, and they see it first.
target_include_directories(nanonav_app BEFORE PRIVATE "${NANONAV_APP_DIR}")
# The firmware's include directories, definitions and options, as cf2 has them.
target_include_directories(nanonav_app PRIVATE
  "$<TARGET_PROPERTY:cf2,INCLUDE_DIRECTORIES>")
target_compile_definitions(nanonav_app PRIVATE
  "$<TARGET_PROPERTY:cf2,COMPILE_DEFINITIONS>")
target_compile_options(nanonav_app PRIVATE
  "$<TARGET_PROPERTY:cf2,COMPILE_OPTIONS>")
# The fork puts its definitions (-DESTIMATOR=..., -DCONFIG_SENSORS_SITL, ...)
# and code-generation flags in its directory's CMAKE_C_FLAGS; the app takes all
# of them but the warning switches, which it replaces by its own, and the
# optimisation level: cf2's -O0 there is overridden by the build type's -O3,
# which comes after it on cf2's command lines and reaches the app as well.
get_directory_property(CF2_SITL_C_FLAGS_ALL
  DIRECTORY "${CF2_SITL_ROOT}/sitl_make" DEFINITION CMAKE_C_FLAGS)
separate_arguments(CF2_SITL_C_FLAGS_ALL UNIX_COMMAND "${CF2_SITL_C_FLAGS_ALL}")
list(FILTER CF2_SITL_C_FLAGS_ALL EXCLUDE REGEX "^-O")
set(CF2_SITL_C_FLAGS ${CF2_SITL_C_FLAGS_ALL})
list(FILTER CF2_SITL_C_FLAGS EXCLUDE REGEX "^-W")
target_compile_options(nanonav_app PRIVATE ${CF2_SITL_C_FLAGS}
  -Wall -Wextra -Wdouble-promotion -Werror)
if(NOT NANONAV_SETPOINT_PRIORITY STREQUAL "")
  target_compile_definitions(nanonav_app PRIVATE
    "NANONAV_SETPOINT_PRIORITY=${NANONAV_SETPOINT_PRIORITY}")
endif()
# The generated version.c comes first in cf2; nothing of the app needs it.
add_dependencies(nanonav_app version_cf)

# (plain signature: the fork links cf2 with the plain one)
target_link_libraries(cf2 nanonav_app)

# --- the include-isolation check, before every link of cf2 ---------------------
# The firmware's two sources that include its planner.h are compiled once more,
# exactly as cf2 compiles them, into an object library that is never linked;
# check_includes.cmake then reads the compiler's dependency files of that
# library and of nanonav_app, and cf2 is not linked unless each side included
# its own planner.h. (A POST_BUILD step on cf2 itself is not possible from
# here: CMake allows those only in the directory that created the target.)
add_library(nanonav_firmware_planner_probe OBJECT
  "${CF2_SITL_ROOT}/src/modules/src/crtp_commander_high_level.c"
  "${CF2_SITL_ROOT}/src/modules/src/planner.c")
target_include_directories(nanonav_firmware_planner_probe PRIVATE
  "$<TARGET_PROPERTY:cf2,INCLUDE_DIRECTORIES>")
target_compile_definitions(nanonav_firmware_planner_probe PRIVATE
  "$<TARGET_PROPERTY:cf2,COMPILE_DEFINITIONS>")
target_compile_options(nanonav_firmware_planner_probe PRIVATE
  "$<TARGET_PROPERTY:cf2,COMPILE_OPTIONS>" ${CF2_SITL_C_FLAGS_ALL})
add_dependencies(nanonav_firmware_planner_probe version_cf)

set(NANONAV_INCLUDE_STAMP "${CMAKE_BINARY_DIR}/nanonav_include_check.stamp")
add_custom_command(OUTPUT "${NANONAV_INCLUDE_STAMP}"
  COMMAND "${CMAKE_COMMAND}"
    "-DBUILD_DIR=${CMAKE_BINARY_DIR}"
    "-DFIRMWARE_PLANNER_H=${CF2_SITL_ROOT}/src/modules/interface/planner.h"
    "-DAPP_PLANNER_H=${NANONAV_APP_DIR}/planner.h"
    -P "${CMAKE_CURRENT_SOURCE_DIR}/check_includes.cmake"
  COMMAND "${CMAKE_COMMAND}" -E touch "${NANONAV_INCLUDE_STAMP}"
  DEPENDS
    "$<TARGET_OBJECTS:nanonav_firmware_planner_probe>"
    "$<TARGET_OBJECTS:nanonav_app>"
    "${CMAKE_CURRENT_SOURCE_DIR}/check_includes.cmake"
  COMMENT "Checking which planner.h the firmware and the app included"
  VERBATIM)
add_custom_target(nanonav_include_check DEPENDS "${NANONAV_INCLUDE_STAMP}")
add_dependencies(nanonav_include_check nanonav_firmware_planner_probe nanonav_app)
add_dependencies(cf2 nanonav_include_check)
